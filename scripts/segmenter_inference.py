"""Inference-side levers of the segmenter on real frames: ensembles and a confidence threshold.

    python scripts/segmenter_inference.py --segmenters SPEC [SPEC ...] [--workdir workdir/segmenter_inference]
                                          [--thresholds 0 0.5 0.6 0.7 0.8 0.9]
                                          [--synthetic data/lmo8_synth_randomised] [--synthetic-split test]
                                          [--real ../shared/data/lmo] [--split test_rgb]

A SPEC is one trained segmenter (a segmenter directory or a workdir with ``segmenter/``)
or an ensemble, ``NAME=DIR+DIR[+DIR ...]``, whose labels come from the mean of its
members' class probabilities (:func:`ctxpose_jax.segmentation.semantic.ensemble_outputs`). Each
threshold ``t`` makes the pixels whose label's probability is below it background before
one region per object is kept (:func:`ctxpose_jax.segmentation.semantic.final_labels` with
``min_confidence=t``; 0 keeps every pixel's label, as ``evaluate.py --segmentation``).

For each SPEC the networks run once per frame of a synthetic held-out split and of the
real split, and every threshold's labels are scored as ``evaluate.py --segmentation``
does (:func:`ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation`; one region per object, masks
rendered from the GT poses where the split has none). The threshold a user would pick is
the one of the best mean IoU on the **synthetic** held-out frames ("chosen" in the
table); the real frames are only evaluated on, as everywhere in ``docs/sim_to_real.md``,
and every threshold's real row is reported beside it. Writes ``WORKDIR/table.md`` and
``table.json`` (with the machine).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from ctxpose_jax.cli import evaluate  # noqa: E402
from ctxpose_jax.evaluation import segmentation_accuracy  # noqa: E402
from ctxpose_jax.io import checkpoints  # noqa: E402
from ctxpose_jax.segmentation import semantic  # noqa: E402

import common  # noqa: E402  (benchmarks/common.py: machine description)


class CachedFrames:
    """A dataset whose frames' true labels are read once (every threshold scores the
    same frames); everything else is the wrapped dataset's."""

    def __init__(self, dataset):
        self._dataset, self._labels = dataset, {}

    def __getattr__(self, name):
        return getattr(self._dataset, name)

    def frame_labels(self, group):
        key = tuple(group)
        if key not in self._labels:
            self._labels[key] = self._dataset.frame_labels(group)
        return self._labels[key]


def parse_spec(spec: str) -> tuple[str, list[pathlib.Path]]:
    """``(name, member directories)`` of a SPEC: ``DIR`` or ``NAME=DIR+DIR...``."""
    if "=" in spec:
        name, members = spec.split("=", 1)
        paths = [pathlib.Path(m) for m in members.split("+") if m]
    else:
        paths = [pathlib.Path(spec)]
        name = paths[0].name
    if not name or not paths:
        raise SystemExit(f"{spec!r}: a segmenter is DIR or NAME=DIR+DIR")
    return name, paths


def load_members(paths) -> tuple[list[tuple], list[int]]:
    """The ``(params, config)`` of each member and their object ids (which must agree)."""
    members, ids = [], None
    for path in paths:
        config, params, metadata = checkpoints.load_segmenter(evaluate.segmenter_directory(path))
        object_ids = [int(o) for o in metadata["object_ids"]]
        if ids is not None and object_ids != ids:
            raise SystemExit(f"{path}: objects {object_ids} differ from the first member's {ids}")
        members.append((params, config))
        ids = object_ids
    return members, ids


def cached_outputs(members):
    """:func:`ctxpose_jax.segmentation.semantic.ensemble_outputs` computed once per distinct image."""
    outputs, cache = semantic.ensemble_outputs(members), {}

    def cached(rgb: np.ndarray):
        key = hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()
        if key not in cache:
            cache[key] = outputs(rgb)
        return cache[key]

    return cached


def sweep(name: str, members, datasets: dict, thresholds) -> list[dict]:
    """One row per threshold: ``{"threshold", <dataset name>: mean scores and per-object IoU}``."""
    outputs, num_objects, rows = cached_outputs(members), members[0][1].num_objects, []
    for t in thresholds:
        row = {"threshold": t}
        for part, dataset in datasets.items():

            def label(rgb, t=t):
                return semantic.final_labels(*outputs(rgb), num_objects, True, t)

            result = segmentation_accuracy.evaluate_segmentation(label, dataset, min_visib_fract=0.1, progress=False)
            row[part] = {**result["mean"], "objects": {k: v["iou"] for k, v in result["objects"].items()}}
        rows.append(row)
        scores = ", ".join(f"{p} IoU {row[p]['iou']:.3f} det {row[p]['detection_rate']:.3f}" for p in datasets)
        print(f"{name} t={t}: {scores}", flush=True)
    return rows


def table(results: dict) -> str:
    lines = [
        "| segmenter | members | threshold | synthetic IoU | synthetic detection | real IoU "
        "| real precision / recall | real detection |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, entry in results.items():
        rows = entry["rows"]
        chosen = max(rows, key=lambda r: r["synthetic"]["iou"])["threshold"]
        for r in rows:
            s, q = r["synthetic"], r["real"]
            mark = " (chosen)" if len(rows) > 1 and r["threshold"] == chosen else ""
            lines.append(
                f"| {name} | {len(entry['members'])} | {r['threshold']:.2f}{mark} | {100 * s['iou']:.1f} "
                f"| {100 * s['detection_rate']:.1f} | {100 * q['iou']:.1f} "
                f"| {100 * q['precision']:.1f} / {100 * q['recall']:.1f} | {100 * q['detection_rate']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--segmenters", nargs="+", required=True, help="DIR or NAME=DIR+DIR (an ensemble)")
    parser.add_argument("--workdir", default="workdir/segmenter_inference")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.0], help="min_confidence values")
    parser.add_argument("--synthetic", default="data/lmo8_synth_randomised", help="synthetic BOP root")
    parser.add_argument("--synthetic-split", default="test", help="its held-out split")
    parser.add_argument("--real", default=str(ROOT.parent / "shared" / "data" / "lmo"), help="real BOP root")
    parser.add_argument("--split", default="test_rgb", help="real split (RGB only is enough)")
    args = parser.parse_args(argv)
    bad = [t for t in args.thresholds if not 0.0 <= t < 1.0]
    if bad:
        parser.error(f"--thresholds must lie in [0, 1), got {bad}")
    specs = [parse_spec(s) for s in args.segmenters]
    names = [name for name, _ in specs]
    if len(set(names)) != len(names):
        parser.error(f"segmenter names repeat: {names} (name ensembles NAME=DIR+DIR)")
    workdir = pathlib.Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    results, opened = {}, {}
    for name, paths in specs:
        members, object_ids = load_members(paths)
        key = tuple(object_ids)
        if key not in opened:
            opened[key] = {
                part: CachedFrames(evaluate.open_dataset(root, split, object_ids, 0.0, True))
                for part, root, split in (
                    ("synthetic", args.synthetic, args.synthetic_split),
                    ("real", args.real, args.split),
                )
            }
        results[name] = {"members": [str(p) for p in paths], "rows": sweep(name, members, opened[key], args.thresholds)}
    text = table(results)
    print(text)
    (workdir / "table.md").write_text(text)
    payload = {
        "machine": common.machine(),
        "synthetic": f"{args.synthetic}/{args.synthetic_split}",
        "real": f"{args.real}/{args.split}",
        "results": results,
    }
    (workdir / "table.json").write_text(json.dumps(payload, indent=1))


if __name__ == "__main__":
    main()
