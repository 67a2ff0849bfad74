"""Sim-to-real study of the segmenter: synthetic recipes scored on real LM-O frames.

    python scripts/sim_to_real.py [--variants plain randomised ...] [--workdir workdir/sim_to_real]
                                  [--real ../shared/data/lmo] [--split test_rgb] [--set PART.FIELD=VALUE ...]

Every variant is the ``lmo8_synth`` config's segmenter stage with its own overrides
(its own synthetic data directory when the generator changes). Each is trained with
``train_and_evaluate_segmenter`` into ``WORKDIR/<variant>`` (resumed, or skipped when
its ``segmenter/`` exists with the same settings), then scored on the real frames with
:func:`ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation` (masks rendered from the GT poses;
the frames are never trained or tuned on) twice: with one region per object (the
default masks) into ``WORKDIR/<variant>/real_<split>/`` (``segmentation.json``,
``segmentation.md``, ``segmentation/`` pictures) and with every pixel of each class
into ``real_<split>_all_regions/``; and on its own training frames (one region per
object) into ``WORKDIR/<variant>/train_split/``: how well it fits what it saw, which
tells underfitting from a gap between the held-out and the seen frames. A variant
with ``segmenter.snapshot_every`` has its snapshots scored the same way (training
frames, held-out synthetic, real; into each snapshot's folder) and tabulated against
the steps in ``WORKDIR/<variant>/snapshots.md``. The
comparison goes to ``WORKDIR/table.md`` and ``table.json``, with the machine, the
training minutes, the training frames' and the held-out synthetic scores (as the
training scored them: one region per object, or every region of the class in the
trainings that kept every region, marked) beside the real ones.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from ctxpose_jax import config as config_lib  # noqa: E402
from ctxpose_jax.configs import load_config  # noqa: E402

import common  # noqa: E402  (benchmarks/common.py: machine description)

RANDOMISED = ["data.synth_appearance=randomised", "data.root=data/lmo8_synth_randomised"]
# the randomised data with four times the training scenes (160; the 40 of RANDOMISED are its first)
RANDOMISED_160 = [
    "data.synth_appearance=randomised",
    "data.root=data/lmo8_synth_randomised_160",
    "data.synth_train_scenes=160",
]
# four times the base recipe's steps (the cosine decay over all 6,000), the segmenter exported every 1,500
STEPS_6000 = ["segmenter.steps=6000", "segmenter.snapshot_every=1500"]


def _two_seeds(name: str, overrides: list[str]) -> dict[str, list[str]]:
    """The variant ``name`` and ``name_seed1``, the same with seed 1: a lever's second seed."""
    return {name: overrides, f"{name}_seed1": [*overrides, "seed=1"]}


VARIANTS = {
    "plain": [],  # the generator's original look, the default segmenter
    "randomised": RANDOMISED,  # domain randomisation (ctxpose_jax.synth.appearance)
    "randomised_wide": [*RANDOMISED, "segmenter.widths=(24, 48, 96, 192)"],  # twice the channels
    "randomised_long": [*RANDOMISED, "segmenter.steps=4000"],  # 2.7 times the steps
    "randomised_groupnorm": [*RANDOMISED, "segmenter.norm=group"],  # group normalisation layers
    "randomised_groupnorm_zoom": [*RANDOMISED, "segmenter.norm=group", "segmenter.zoom=0.5"],  # and random zoom
    # group normalisation and twice the learning rate
    "randomised_groupnorm_lr4e-3": [*RANDOMISED, "segmenter.norm=group", "segmenter.learning_rate=0.004"],
    "randomised_groupnorm_long": [*RANDOMISED, "segmenter.norm=group", "segmenter.steps=3000"],  # and twice the steps
    # group normalisation and four times the training frames
    "randomised_groupnorm_frames4x": [*RANDOMISED_160, "segmenter.norm=group"],
    # the group-normalised row with another seed (initialisation and batch order): the rows' spread
    "randomised_groupnorm_seed1": [*RANDOMISED, "segmenter.norm=group", "seed=1"],
    # group normalisation, 1.5 times the resolution (scale 0.6) trained on crops of the old size: same step cost
    "randomised_groupnorm_scale0.6_crops": [
        *RANDOMISED,
        "segmenter.norm=group",
        "segmenter.scale=0.6",
        "segmenter.crop=(192, 256)",
    ],
    # group normalisation, half the distractors painted in the objects' colours (own data directory)
    **_two_seeds(
        "randomised_groupnorm_objcolour",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_objcolour",
            "data.synth_object_coloured_distractors=0.5",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, half the pictures (background, table sheets, distractors) real photographs
    # (the photos extra; own data directory)
    "randomised_groupnorm_photos": [
        "data.synth_appearance=randomised",
        "data.root=data/lmo8_synth_randomised_photos",
        "data.synth_photographs=0.5",
        "segmenter.norm=group",
    ],
    # the same with seed 1: the lever's second seed
    "randomised_groupnorm_photos_seed1": [
        "data.synth_appearance=randomised",
        "data.root=data/lmo8_synth_randomised_photos",
        "data.synth_photographs=0.5",
        "segmenter.norm=group",
        "seed=1",
    ],
    # group normalisation, every stage at half resolution (space-to-depth stem): a cheaper step
    "randomised_groupnorm_stem2": [*RANDOMISED, "segmenter.norm=group", "segmenter.stem=2"],
    # the same with twice the widths: the capacity the full-resolution stages cost, at about the base step's cost
    "randomised_groupnorm_stem2_wide": [
        *RANDOMISED,
        "segmenter.norm=group",
        "segmenter.stem=2",
        "segmenter.widths=(24, 48, 96, 192)",
    ],
    # the half-resolution network on images at twice the scale: the base's stage resolutions, twice the input detail
    "randomised_groupnorm_stem2_scale0.8": [
        *RANDOMISED,
        "segmenter.norm=group",
        "segmenter.stem=2",
        "segmenter.scale=0.8",
    ],
    # group normalisation, every object class the same total weight in the loss (rare objects' pixels more)
    "randomised_groupnorm_balanced": [*RANDOMISED, "segmenter.norm=group", "segmenter.balance=True"],
    # group normalisation, the light casting shadows (own data directory)
    "randomised_groupnorm_shadows": [
        "data.synth_appearance=randomised",
        "data.root=data/lmo8_synth_randomised_shadows",
        "data.synth_shadows=True",
        "segmenter.norm=group",
    ],
    # group normalisation, 6 to 8 of the 8 objects in every scene instead of 3 to 6: the real frames' crowding
    # (LM-O shows all 8 in every frame; the median real instance is 89 % visible, the synthetic 100 %)
    "randomised_groupnorm_crowded": [
        "data.synth_appearance=randomised",
        "data.root=data/lmo8_synth_randomised_crowded",
        "data.synth_objects=(6, 8)",
        "segmenter.norm=group",
    ],
    # group normalisation, the clutter's colours (table, distractors, background) no more saturated than 0.45:
    # their median HSV saturation near the real frames' 0.22 (57/255) instead of the base renders' 0.45-0.52
    **_two_seeds(
        "randomised_groupnorm_greyclutter",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_greyclutter",
            "data.synth_clutter_saturation=0.45",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, training frames' brightness and contrast factors in [0.5, 1.5] and saturation in
    # [0.4, 1.6] instead of 0.8-1.2 (hue as before): real clutter is 0.42 times the renders' median saturation
    **_two_seeds(
        "randomised_groupnorm_jitter",
        [
            *RANDOMISED,
            "segmenter.norm=group",
            "segmenter.colour_jitter=(0.5, 0.5, 0.6, 0.05)",
        ],
    ),
    # group normalisation, half the objects standing upright (model z up, as in LM-O's real RGB-D frame) instead of
    # in a stable pose of the convex hull, which gives the glue's and the driller's upright pose rarely or never
    **_two_seeds(
        "randomised_groupnorm_upright",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_upright",
            "data.synth_upright=0.5",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, the clutter and the room of a real desk: half the distractors shapes of several parts
    # (mugs, bottles, toy cars, figurines, lamps, tools) and, in half the scenes, a finite table with edges and legs
    # on a floor inside walls instead of a 3 m board before a picture (the real frames' table edge and carpet are
    # labelled can and holepuncher; their clutter is household things, not primitives)
    **_two_seeds(
        "randomised_groupnorm_desk",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_desk",
            "data.synth_compound_distractors=0.5",
            "data.synth_room=0.5",
            "segmenter.norm=group",
        ],
    ),
    # the desk's clutter alone (half the distractors shapes of several parts: mugs, bottles, toy cars, figurines, lamps,
    # tools; the 3 m board before a picture as in the base recipe): the desk row changed clutter and room at once, the
    # room alone did not help, and the real frames' false objects are household things on the table
    **_two_seeds(
        "randomised_groupnorm_compound",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_compound",
            "data.synth_compound_distractors=0.5",
            "segmenter.norm=group",
        ],
    ),
    # the desk's room alone (half the scenes a finite table on a floor inside walls, the distractors primitives as in
    # the base recipe): the desk row changed both at once, and the real frames' table edge and carpet are what the
    # room is for
    **_two_seeds(
        "randomised_groupnorm_room",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_room",
            "data.synth_room=0.5",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, three in four distractors in one plain colour instead of one in four: with pictures on the
    # other three, the objects are the renders' plain-coloured things, and the real frames' errors are plain-coloured
    # clutter (a yellow box, a dark pot, a pink box) taken for objects (scripts/appearance_swap.py: the surroundings)
    **_two_seeds(
        "randomised_groupnorm_plain",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_plain",
            "data.synth_plain_distractors=0.75",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, Adam's step size warmed up linearly over the first 100 steps before the cosine decay
    # (seeds of one recipe end far apart in held-out IoU; Adam's first full-size steps are the usual suspect)
    **_two_seeds("randomised_groupnorm_warmup", [*RANDOMISED, "segmenter.norm=group", "segmenter.warmup_steps=100"]),
    # group normalisation, a fifth encoder stage of 192 channels: about twice the receptive field, for the shapes that
    # tell the near-white can, eggbox and glue apart (the segmenter underfits even its training frames)
    **_two_seeds(
        "randomised_groupnorm_deep", [*RANDOMISED, "segmenter.norm=group", "segmenter.widths=(12, 24, 48, 96, 192)"]
    ),
    # group normalisation, object pixels weighted 2 instead of 5 in the cross-entropy: the real frames' errors are
    # mostly clutter taken for objects (the base recipe's real precision 27-30 %), which the weight 5 makes cheap
    **_two_seeds("randomised_groupnorm_weight2", [*RANDOMISED, "segmenter.norm=group", "segmenter.object_weight=2.0"]),
    # group normalisation, four times the steps: whether the underfit training frames (25-31 % IoU at 1,500 steps)
    # fit with the budget, and the real ones follow
    **_two_seeds("randomised_groupnorm_steps6000", [*RANDOMISED, "segmenter.norm=group", *STEPS_6000]),
    # four times the steps on four times the frames (1,920; each seen 12 times, as the 480 at 1,500 steps): whether
    # the held-out and the real scores follow the training frames' once the 480 frames are no longer overfitted
    **_two_seeds("randomised_groupnorm_frames4x_steps6000", [*RANDOMISED_160, "segmenter.norm=group", *STEPS_6000]),
    # group normalisation, the cameras of the real scene: 0.7-1.4 m from the scene's centre, 40-85 degrees above the
    # table (LM-O's RGB-D frame 000002/000003: objects 0.98-1.26 m away, the camera 51-71 degrees up) instead of
    # 0.4-1.5 m at 10-70 degrees, whose low views show the horizon and the background picture, which no real frame does
    **_two_seeds(
        "randomised_groupnorm_views",
        [
            "data.synth_appearance=randomised",
            "data.root=data/lmo8_synth_randomised_views",
            "data.synth_camera_distance=(0.7, 1.4)",
            "data.synth_camera_elevation=(40.0, 85.0)",
            "segmenter.norm=group",
        ],
    ),
    # group normalisation, half the training frames grey: the real frames' errors are clutter of an object's colour
    # taken for it (a yellow box for the duck, a dark pot for the driller), which colour cannot tell apart, shape can
    **_two_seeds("randomised_groupnorm_greyscale", [*RANDOMISED, "segmenter.norm=group", "segmenter.greyscale=0.5"]),
}


def variant_config(name: str, overrides=()) -> config_lib.TrainConfig:
    config = load_config("lmo8_synth")
    for assignment in [*VARIANTS[name], *overrides]:
        config = config_lib.parse_override(config, assignment)
    return config


def _with_defaults(saved: dict, defaults: dict) -> dict:
    """``saved`` with the fields it lacks (added to the config after it was written) at their defaults."""
    merged = dict(saved)
    for key, value in defaults.items():
        if key not in merged:
            merged[key] = value
        elif isinstance(value, dict) and isinstance(merged[key], dict):
            merged[key] = _with_defaults(merged[key], value)
    return merged


def _trained(config, workdir: pathlib.Path) -> bool:
    saved = workdir / "segmenter_config.json"
    if not (workdir / "segmenter" / "segmenter.json").is_file() or not saved.is_file():
        return False
    as_json = lambda c: json.loads(json.dumps(config_lib.to_dict(c)))
    return as_json(config) == _with_defaults(json.loads(saved.read_text()), as_json(config_lib.TrainConfig()))


def score_on_real(workdir: pathlib.Path, real: str, split: str, pictures: int, one_region: bool = True) -> dict:
    from ctxpose_jax.cli import evaluate

    out = workdir / (f"real_{split}" if one_region else f"real_{split}_all_regions")
    return evaluate.evaluate_segmentation(workdir, real, split, out, 0.1, pictures, False, one_region)


def score_on_training_frames(workdir: pathlib.Path, config, pictures: int) -> dict:
    from ctxpose_jax.cli import evaluate

    data = config.data
    return evaluate.evaluate_segmentation(
        workdir, data.root, data.train_split, workdir / "train_split", 0.1, pictures, False
    )


def score_snapshots(workdir: pathlib.Path, config, real: str, split: str) -> list[dict]:
    """Scores every ``WORKDIR/segmenter_snapshots/step_*`` (``segmenter.snapshot_every``) on
    the training frames, the held-out synthetic split and the real split (one region per
    object, no pictures), each into its own folder of the snapshot: the fit against the steps."""
    from ctxpose_jax.cli import evaluate

    rows = []
    for snapshot in sorted((workdir / "segmenter_snapshots").glob("step_*")):
        step = int(snapshot.name.removeprefix("step_"))
        if step >= config.segmenter.steps:
            continue  # the final segmenter, scored as such
        scores = {
            part: evaluate.evaluate_segmentation(snapshot, root, part_split, snapshot / folder, 0.1, 0, False)
            for part, root, part_split, folder in [
                ("training_frames", config.data.root, config.data.train_split, "train_split"),
                ("synthetic", config.data.root, config.data.test_split, "test_split"),
                ("real", real, split, f"real_{split}"),
            ]
        }
        rows.append({"step": step, **scores})
    return rows


def snapshot_table(name: str, snapshots: list[dict], final: dict) -> str:
    """The fit against the steps: the snapshots' rows, then the final segmenter's."""
    pct = lambda v: f"{100 * v:.1f}"
    lines = [
        f"{name}: the segmenter at its snapshots' steps and at the end (one region per object)",
        "",
        "| step | training frames' IoU | held-out synthetic IoU | real IoU | real precision | real recall | "
        "real detection |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in [*snapshots, final]:
        real, seen, held_out = (row[part]["mean"] for part in ("real", "training_frames", "synthetic"))
        lines.append(
            f"| {row['step']} | {pct(seen['iou'])} | {pct(held_out['iou'])} | "
            f"{pct(real['iou'])} | {pct(real['precision'])} | {pct(real['recall'])} | {pct(real['detection_rate'])} |"
        )
    return "\n".join(lines) + "\n"


def write_table(rows: dict, machine: dict) -> str:
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"
    names = list(next(iter(rows.values()))["real"]["objects"])
    lines = [
        "| variant | training (min) | training frames' IoU | synthetic IoU | real IoU | real precision | real recall | "
        "real detection | real IoU, all regions | real detection, all regions | "
        + " | ".join(f"IoU {n}" for n in names)
        + " |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + "---:|" * len(names),
    ]
    for name, r in rows.items():
        real, every, synthetic = r["real"], r["real_all_regions"], r["synthetic"]
        marker = "" if synthetic.get("one_region") else "*"
        lines.append(
            f"| {name} | {synthetic['train_seconds'] / 60:.1f} | {pct(r['training_frames']['mean']['iou'])} | "
            f"{pct(synthetic['mean']['iou'])}{marker} | "
            f"{pct(real['mean']['iou'])} | {pct(real['mean']['precision'])} | {pct(real['mean']['recall'])} | "
            f"{pct(real['mean']['detection_rate'])} | {pct(every['mean']['iou'])} | "
            f"{pct(every['mean']['detection_rate'])} | "
            + " | ".join(pct(real["objects"][n]["iou"]) for n in names)
            + " |"
        )
    lines += [
        "",
        "Real scores with one region per object (the default masks) unless said; per-object IoU likewise. "
        "* synthetic scores of a training that kept every region of each class.",
        f"Machine: {machine['cpu']}, {machine['cores_available']} cores, jax {machine['jax']}.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--workdir", default="workdir/sim_to_real")
    parser.add_argument("--real", default=str(ROOT.parent / "shared" / "data" / "lmo"), help="BOP dataset root")
    parser.add_argument("--split", default="test_rgb", help="real split (RGB only is enough)")
    parser.add_argument("--pictures", type=int, default=4, help="real frames drawn per variant")
    parser.add_argument("--set", action="append", default=[], metavar="PART.FIELD=VALUE", help="for every variant")
    args = parser.parse_args(argv)
    from ctxpose_jax.training import train_segmenter

    rows = {}
    for name in args.variants:
        workdir = pathlib.Path(args.workdir) / name
        config = variant_config(name, args.set)
        if not _trained(config, workdir):
            print(f"== {name} -> {workdir}", flush=True)
            train_segmenter.train_and_evaluate_segmenter(config, workdir)
        synthetic = json.loads((workdir / "segmenter_results.json").read_text())
        rows[name] = {
            "synthetic": synthetic,
            "real": score_on_real(workdir, args.real, args.split, args.pictures),
            "real_all_regions": score_on_real(workdir, args.real, args.split, args.pictures, one_region=False),
            "training_frames": score_on_training_frames(workdir, config, args.pictures),
        }
        if config.segmenter.snapshot_every:
            rows[name]["snapshots"] = score_snapshots(workdir, config, args.real, args.split)
            final = {"step": config.segmenter.steps, **rows[name]}
            (workdir / "snapshots.md").write_text(snapshot_table(name, rows[name]["snapshots"], final))
            print((workdir / "snapshots.md").read_text(), flush=True)
        print(f"{name}: real mean IoU {rows[name]['real']['mean']['iou']:.3f}", flush=True)
    machine = common.machine()
    table = write_table(rows, machine)
    out = pathlib.Path(args.workdir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table)
    (out / "table.json").write_text(json.dumps({"machine": machine, "variants": rows}, indent=2))
    print(table)


if __name__ == "__main__":
    main()
