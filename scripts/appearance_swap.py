"""Where the segmenter's real-image errors come from: the objects or their surroundings.

    python scripts/appearance_swap.py --checkpoints DIR [DIR ...] [--workdir workdir/appearance_swap]
                                      [--real ../shared/data/lmo] [--split test_rgb] [--seed 0]
                                      [--versions VERSION ...]

Builds versions of every frame of a real BOP split without depth (LM-O's 40 RGB
frames by default) and scores each segmenter on each, as ``evaluate.py --segmentation``
does (one region per object, masks rendered from the GT poses). The frames cross two
factors:

- the objects: the real ones (the frame's pixels inside the GT-posed models'
  silhouettes), or our renders of the same models at the same GT poses, shaded and
  photographed as the randomised recipe does (a light of
  :func:`ctxpose_jax.synth.appearance.sample_light`, then
  :func:`~ctxpose_jax.synth.appearance.camera_effects` on the whole frame, of which the
  objects' pixels are kept);
- their surroundings: the real frame, or uniform grey (128).

``real_objects_real_surroundings`` is the real frame itself (scored from the real split); a fifth version,
``real_objects_near_surroundings``, keeps the real frame within :data:`NEAR` pixels of
the silhouettes and is grey beyond (the objects' neighbours and occluders without the
far table, walls and furniture). The silhouettes are the
evaluation's masks, so a swapped object covers exactly the pixels it is scored on (the
bench vise that the annotations lack still hides a few of the real objects' pixels).
Each segmenter's results go to ``WORKDIR/<checkpoint name>/<version>/``
(``segmentation.json``, ``.md``, pictures); the other versions' frames to
``WORKDIR/frames/<version>/`` (a BOP root whose ``models`` links to the real one); the comparison, with the machine, to
``WORKDIR/table.md`` and ``table.json``. The real frames are only evaluated on, as
everywhere in ``docs/sim_to_real.md``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys

import cv2
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from ctxpose_jax.cli import evaluate  # noqa: E402
from ctxpose_jax.data import bop  # noqa: E402
from ctxpose_jax.lib3d import render  # noqa: E402
from ctxpose_jax.synth import appearance, catalogue  # noqa: E402

import common  # noqa: E402  (benchmarks/common.py: machine description)

VERSIONS = (
    "real_objects_real_surroundings",
    "rendered_objects_real_surroundings",
    "real_objects_grey_surroundings",
    "rendered_objects_grey_surroundings",
    "real_objects_near_surroundings",
)
GREY = 128
NEAR = 32  #: pixels of real surroundings kept around the silhouettes in ``real_objects_near_surroundings``
_NEAR_DISC = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * NEAR + 1, 2 * NEAR + 1))


def rendered_objects(rendered: render.SceneRender, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` (uint8) with the pixels of ``rendered``'s meshes replaced by their vertex
    colours under a randomised recipe's light and camera (the camera's blur and JPEG
    mix the frame's own pixels into the objects' edges, as in a render)."""
    shaded = appearance.shade(rendered, rendered.colour, appearance.sample_light(rng))
    on = rendered.instance >= 0
    linear = np.where(on[..., None], shaded, rgb.astype(np.float32) / 255.0)
    photographed = appearance.camera_effects(linear, rng)
    return np.where(on[..., None], photographed, rgb)


def write_versions(real: pathlib.Path, split: str, out: pathlib.Path, seed: int) -> dict[str, pathlib.Path]:
    """Writes the swapped versions of ``real/split`` under ``out``; returns each
    version's BOP root (``real`` itself for ``real_objects_real_surroundings``)."""
    objects = {o.obj_id: o for o in catalogue.load_bop_catalogue(real / "models")}
    roots = {"real_objects_real_surroundings": real}
    written = [version for version in VERSIONS if version not in roots]
    for version in written:
        roots[version] = out / version
        roots[version].mkdir(parents=True, exist_ok=True)
        link = roots[version] / "models"
        if not link.exists():
            link.symlink_to((real / "models").resolve())
    rng = np.random.default_rng(seed)
    for scene_dir in sorted(p for p in (real / split).iterdir() if p.is_dir() and p.name.isdigit()):
        gt, cameras = bop.load_scene_gt(scene_dir), bop.load_scene_camera(scene_dir)
        for version in written:
            target = roots[version] / split / scene_dir.name
            (target / "rgb").mkdir(parents=True, exist_ok=True)
            for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
                if (scene_dir / name).is_file():
                    shutil.copyfile(scene_dir / name, target / name)
        for im_id, entries in sorted(gt.items()):
            path = next(scene_dir.glob(f"rgb/{im_id:06d}.*"), None)
            if path is None:
                raise FileNotFoundError(f"{scene_dir / 'rgb'}: no image {im_id:06d}")
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{path}: not a readable image")
            rgb = np.ascontiguousarray(bgr[..., ::-1])
            height, width = rgb.shape[:2]
            missing = [e["obj_id"] for e in entries if e["obj_id"] not in objects]
            if missing:
                raise ValueError(f"{scene_dir / 'scene_gt.json'}: image {im_id} has objects {missing} without models")
            rendered = render.render_depth(
                [objects[e["obj_id"]].mesh for e in entries],
                [(e["R"], e["t"]) for e in entries],
                cameras[im_id]["K"],
                width,
                height,
            )
            silhouettes = (rendered.instance >= 0).astype(np.uint8)
            near = cv2.dilate(silhouettes, _NEAR_DISC)[..., None] > 0
            on = silhouettes[..., None] > 0
            grey = np.full_like(rgb, GREY)
            images = {
                "rendered_objects_real_surroundings": rendered_objects(rendered, rgb, rng),
                "real_objects_grey_surroundings": np.where(on, rgb, grey),
                "rendered_objects_grey_surroundings": rendered_objects(rendered, grey, rng),
                "real_objects_near_surroundings": np.where(near, rgb, grey),
            }
            for version, image in images.items():
                name = roots[version] / split / scene_dir.name / "rgb" / f"{im_id:06d}.png"
                cv2.imwrite(str(name), np.ascontiguousarray(image[..., ::-1]))
    return roots


def table(rows: list[dict]) -> str:
    lines = [
        "| segmenter | objects | surroundings | IoU | precision | recall | detection |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        objects, surroundings = r["version"].split("_objects_")
        lines.append(
            f"| {r['checkpoint']} | {objects} | {surroundings.replace('_surroundings', '')} | "
            f"{100 * r['iou']:.1f} | {100 * r['precision']:.1f} | {100 * r['recall']:.1f} | "
            f"{100 * r['detection_rate']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoints", nargs="+", required=True, help="workdirs with segmenter/ (or segmenter dirs)")
    parser.add_argument("--workdir", default="workdir/appearance_swap")
    parser.add_argument("--real", default=str(ROOT.parent / "shared" / "data" / "lmo"))
    parser.add_argument("--split", default="test_rgb")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rendered objects' lights and cameras")
    parser.add_argument("--versions", nargs="+", choices=VERSIONS, default=VERSIONS, help="versions to score")
    args = parser.parse_args()
    workdir = pathlib.Path(args.workdir)
    real = pathlib.Path(args.real)
    if not (real / args.split).is_dir():
        raise SystemExit(f"{real / args.split}: split directory not found")
    roots = write_versions(real, args.split, workdir / "frames", args.seed)
    rows = []
    for checkpoint in args.checkpoints:
        name = pathlib.Path(checkpoint).name
        for version in args.versions:
            root = roots[version]
            print(f"== {name}: {version}", flush=True)
            results = evaluate.evaluate_segmentation(
                checkpoint, root, args.split, workdir / name / version, 0.1, 4, False
            )
            rows.append(
                {
                    "checkpoint": name,
                    "version": version,
                    **results["mean"],
                    "objects": {o: r["iou"] for o, r in results["objects"].items()},
                }
            )
    text = table(rows)
    print(text)
    (workdir / "table.md").write_text(text)
    payload = {"machine": common.machine(), "real": str(real), "split": args.split, "seed": args.seed, "rows": rows}
    (workdir / "table.json").write_text(json.dumps(payload, indent=1))


if __name__ == "__main__":
    main()
