"""Poses of the known objects in RGB-D frames (the Predictor of ctxpose_jax.inference.predictor).

    ctxpose-predict --checkpoint DIR (--rgb a.png --depth b.png --camera cam.json
                                  | --scene BOP_SCENE_OR_SPLIT [--image-id N] [--targets test_targets_bop19.json])
                                  --out OUT [--masks LABELS.png|MASK_DIR] [--gt [SCENE_GT]] [--objects 1 5 ...]
                                  [--iterations 2] [--icp 60] [--hypotheses 2] [--min-score 0.2]
                                  [--models MODELS_DIR [--icp-points 2000]] [--segmenter DIR]

DIR is a training workdir (model/ and, for predicted masks, segmenter/ from
train.py --stage segmenter) or a model directory. One frame is --rgb, --depth and --camera
(JSON with cam_K: 9 numbers, row-major, as BOP's scene_camera.json entries; or K: 3 x 3; or
fx, fy, cx, cy as BOP's camera.json; or a scene_camera.json and --image-id; depth_scale, mm per
depth unit, default 1, converts the 16-bit depth PNG). --scene is a BOP scene (rgb/, depth/,
scene_camera.json; no ground truth needed) or a split of such scenes: every image of it, or
--image-id alone, or the images and objects a BOP test_targets_bop19.json lists, through
networks compiled once, into one results file. --masks replaces the segmenter: a label image
(pixel value = object id), a directory of one mask per object (*obj_NNNNNN.png) or a BOP
mask_visib directory. With the objects' model points (those the model directory carries, or
--models), each object's pose is verified against the depth: the network's --hypotheses
distinct poses, each also turned about the model's axes, refined, fitted by --icp ICP
iterations and scored by how well they explain the depth; the best is kept with its score in
[0, 1], and an object scoring under --min-score is reported lost ("no fit to depth"). One
instance per object and frame.

Writes OUT/predictions.json (per frame: scene and image id, seconds, and per object: id, R, t
in metres, score, confidence, box, or the reason it was lost), OUT/results_bop.csv (the BOP19
results format: R row-major, t in mm, the score, the image's seconds after compilation) and
the overlays: OUT/overlay.png for one frame, OUT/overlays/SCENE_IMAGE.png for several (with
--gt, the ground-truth boxes beside the estimates). A file that cannot be used ends a
one-frame run with one line naming it and exit code 2; with several frames it is reported,
counted in predictions.json's failed_frames, and the run exits with code 1 after the others.
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys
from typing import NamedTuple

import numpy as np

from ctxpose_jax.cli import common
from ctxpose_jax.inference.predictor import Predictor, sample_model_points
from ctxpose_jax.io import frames
from ctxpose_jax.pose.verification import VerificationConfig
from ctxpose_jax.utils import files

__all__ = ["main"]


class _FrameRef(NamedTuple):
    """One frame the command line names, read when its turn comes."""

    scene_id: int
    im_id: int
    read: object  #: () -> RGBDFrame
    masks: str | None  #: --masks, read for im_id
    objects: list | None  #: object ids to look for (None: every one found)
    ground_truth: object  #: () -> [(obj_id, R, t)]


def _ground_truth(path, im_id):
    """``() -> [(obj_id, R, t)]``: image ``im_id``'s ground truth in ``path``, for the overlay."""
    return lambda: [(g["obj_id"], g["R"], g["t"]) for g in frames.read_ground_truth(path, im_id)]


def _frame_refs(args) -> list[_FrameRef]:
    """The frames the command line names, in order; a file that cannot be used raises
    ``ValueError`` naming it."""
    objects = args.objects
    if not args.scene:
        missing = [name for name in ("rgb", "depth", "camera") if getattr(args, name) is None]
        if missing:
            raise ValueError(f"give --{', --'.join(missing)} (or --scene DIR)")
        if args.targets:
            raise ValueError("--targets selects the images of a --scene")
        if args.gt == "scene":
            raise ValueError("--gt without a file reads the scene_gt.json of a --scene: give the file")
        im_id = args.image_id if args.image_id is not None else 0
        gt = _ground_truth(args.gt, im_id) if args.gt else list
        read = functools.partial(frames.read_frame, args.rgb, args.depth, args.camera, args.image_id)
        return [_FrameRef(args.scene_id or 0, im_id, read, args.masks, objects, gt)]
    scenes = frames.scene_directories(args.scene)
    if args.masks and len(scenes) > 1:
        raise ValueError(f"{args.scene}: --masks with a split of {len(scenes)} scenes: give one scene")
    targets = frames.read_targets(args.targets) if args.targets else None
    refs = []
    for scene in scenes:
        scene_id = int(scene.name) if scene.name.isdigit() else 0
        if args.scene_id is not None and len(scenes) == 1:
            scene_id = args.scene_id
        ids = [args.image_id] if args.image_id is not None else frames.scene_image_ids(scene)
        gt_path = scene / "scene_gt.json" if args.gt == "scene" else args.gt
        for im_id in ids:
            wanted = objects
            if targets is not None:
                if (scene_id, im_id) not in targets:
                    continue
                wanted = sorted(set(targets[(scene_id, im_id)]) & set(objects or targets[(scene_id, im_id)]))
            read = functools.partial(frames.read_scene_frame, scene, im_id)
            gt = _ground_truth(gt_path, im_id) if gt_path else list
            refs.append(_FrameRef(scene_id, im_id, read, args.masks, wanted, gt))
    if not refs:
        raise ValueError(f"{args.targets or args.scene}: no images to predict")
    return refs


def _read(ref: _FrameRef):
    """``(frame, masks or None, ground truth)`` of one frame named on the command line."""
    frame = ref.read()
    masks = frames.read_masks(ref.masks, ref.im_id) if ref.masks else None
    if masks is not None and any(m.shape != frame.depth.shape for m in masks.values()):
        raise ValueError(f"{ref.masks}: masks are not of the frame's size {frame.depth.shape}")
    return frame, masks, ref.ground_truth()


def _predict(predictor, ref: _FrameRef, frame, masks):
    """``(detections, times)`` of one frame, timed without compilation: a frame whose call
    compiled a new input shape is run again for its times (the poses are the same)."""
    seen = len(predictor.shapes_seen)
    detections, times = predictor.predict_with_times(frame.rgb, frame.depth, frame.K, ref.objects, masks)
    if len(predictor.shapes_seen) != seen:
        detections, times = predictor.predict_with_times(frame.rgb, frame.depth, frame.K, ref.objects, masks)
    return detections, times


def _summary(ref, detections, seconds) -> str:
    found = sum(d.lost is None for d in detections)
    return f"scene {ref.scene_id} image {ref.im_id}: {found} poses, {len(detections) - found} lost, {seconds:.2f} s"


def main(argv=None):
    import cv2

    from ctxpose_jax import __version__
    from ctxpose_jax.data import bop
    from ctxpose_jax.utils import visualization

    parser = argparse.ArgumentParser(prog="ctxpose-predict", description=__doc__,
                                     formatter_class=common.HelpFormatter)  # fmt: skip
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")
    parser.add_argument("--checkpoint", required=True, help="training workdir or model directory")
    parser.add_argument("--rgb", help="colour image")
    parser.add_argument("--depth", help="16-bit depth PNG (depth_scale mm per unit)")
    parser.add_argument("--camera", help="camera JSON (cam_K / K / fx fy cx cy, depth_scale; or scene_camera.json)")
    parser.add_argument("--scene", help="a BOP scene directory (rgb/, depth/, scene_camera.json) or a split of "
                        "scenes, instead of --rgb/--depth/--camera: every image, or --image-id's")  # fmt: skip
    parser.add_argument("--image-id", type=int, default=None, help="one image's id in a BOP scene or scene_camera.json")
    parser.add_argument("--targets", default=None, help="a BOP test_targets_bop19.json: only its images and objects "
                        "of --scene")  # fmt: skip
    parser.add_argument("--scene-id", type=int, default=None, help="scene id in the BOP results CSV (default: the "
                        "scene directory's number, or 0)")  # fmt: skip
    parser.add_argument(
        "--masks",
        default=None,
        help="visible masks instead of the segmenter: a label image "
        "(pixel value = object id), a directory of *obj_NNNNNN.png, or a BOP mask_visib directory",
    )
    parser.add_argument("--gt", nargs="?", const="scene", default=None, metavar="SCENE_GT",
                        help="draw the ground truth in the overlay: the --scene's scene_gt.json, or this file "
                        "(a scene_gt.json or a list of its entries)")  # fmt: skip
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--objects", type=int, nargs="*", default=None, help="object ids to look for")
    parser.add_argument("--iterations", type=int, default=2, help="refinement iterations")
    parser.add_argument("--models", default=None, help="BOP models directory: boxes in the overlay, and points "
                        "for ICP and verification instead of those the model directory carries")  # fmt: skip
    parser.add_argument(
        "--icp",
        type=int,
        default=None,
        metavar="N",
        help="N ICP iterations against the observed cloud after the refinement (default: 60 with model points, else 0)",
    )
    parser.add_argument("--icp-points", type=int, default=2000, help="points per object sampled from --models")
    parser.add_argument("--hypotheses", type=int, default=VerificationConfig().hypotheses, help="the network's "
                        "distinct poses per object verified against the depth, each also turned about the model's "
                        "axes (0: the network's pose alone, unverified)")  # fmt: skip
    parser.add_argument("--min-score", type=float, default=VerificationConfig().min_score, help="objects whose "
                        "verified pose scores less are reported lost")  # fmt: skip
    common.add_region_options(parser)
    parser.add_argument("--segmenter", default=None, help="segmenter directory to use instead of the checkpoint's")
    parser.add_argument(
        "--all-regions",
        action="store_true",
        help="an object's mask is every pixel of its class (default: its most confident connected region only)",
    )
    args = parser.parse_args(argv)
    try:
        refs = _frame_refs(args)
        first = _read(refs[0]) if len(refs) == 1 else None  # a bad file ends the command before the model loads
        model_points = extents = None
        if args.models:
            info = bop.load_models_info(args.models)
            vertices = {o: bop.load_model_points(args.models, o) for o in info}
            model_points = sample_model_points(vertices, args.icp_points)
            extents = {o: visualization.box_extents(v) for o, v in vertices.items()}
        verification = common.verification_of(args)
        print(f"loading {args.checkpoint}; the first frame compiles the networks", file=sys.stderr)
        predictor = Predictor.load(
            args.checkpoint,
            iterations=args.iterations,
            segmenter=args.segmenter,
            icp_iterations=args.icp,
            model_points=model_points,
            one_region=not args.all_regions,
            verification=verification,
        )
        extents = extents or predictor.extents
        predicted = _predict(predictor, refs[0], *first[:2]) if first else None
    except (ValueError, OSError) as err:
        common.fail(parser, err)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if len(refs) > 1:
        (out / "overlays").mkdir(exist_ok=True)
    records, estimates, failed = [], [], []
    for k, ref in enumerate(refs):
        try:
            frame, masks, ground_truth = first or _read(ref)
            detections, times = predicted or _predict(predictor, ref, frame, masks)
        except (ValueError, OSError) as err:
            failed.append({"scene_id": ref.scene_id, "im_id": ref.im_id, "error": str(err)})
            print(f"scene {ref.scene_id} image {ref.im_id}: cannot be used: {err}", file=sys.stderr)
            continue
        seconds = float(times.total)
        records.append(
            {
                "scene_id": ref.scene_id,
                "im_id": ref.im_id,
                "seconds": seconds,
                "seconds_per_stage": times._asdict(),
                "objects": [d.to_json() for d in detections],
            }
        )
        estimates += [bop.Estimate(ref.scene_id, ref.im_id, d.obj_id, d.detection_score, d.R, d.t, seconds)
                      for d in detections if not d.lost]  # fmt: skip
        image = visualization.pose_overlay(frame.rgb, frame.K, detections, extents, predictor.diameters,
                                           predictor.names, ground_truth)  # fmt: skip
        name = "overlay.png" if len(refs) == 1 else f"overlays/{ref.scene_id:06d}_{ref.im_id:06d}.png"
        cv2.imwrite(str(out / name), image[..., ::-1])
        if len(refs) == 1:
            for d in detections:
                what = predictor.names.get(d.obj_id, "")
                print(f"object {d.obj_id}{' (' + what + ')' if what else ''}: " + (
                    f"lost ({d.lost})" if d.lost else f"t = {np.round(d.t, 4).tolist()} m, "
                    + (f"score {d.score:.2f}, " if d.score is not None else "") + f"confidence {d.confidence:.3f}"
                ))  # fmt: skip
        print(_summary(ref, detections, seconds) + (f" ({k + 1} of {len(refs)})" if len(refs) > 1 else ""))
    files.write_json_atomically(out / "predictions.json", {
        "units": "metres; x_cam = R x_model + t", "checkpoint": str(args.checkpoint), "iterations": args.iterations,
        "icp_iterations": predictor.icp_iterations, "verified": predictor.verification is not None,
        "seconds": "per image, without compilation", "frames": records, "failed_frames": failed,
    })  # fmt: skip
    bop.write_results_csv(out / "results_bop.csv", estimates)
    overlays = out / ("overlay.png" if len(refs) == 1 else "overlays")
    print(f"wrote {out / 'predictions.json'}, {out / 'results_bop.csv'} and {overlays}"
          + (f"; {len(failed)} of {len(refs)} frames could not be used" if failed else ""))  # fmt: skip
    if failed:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
