"""The evaluation command (``python evaluate.py`` / ``ctxpose-evaluate``): evaluates a trained
checkpoint on a dataset, or scores a BOP results file or a segmenter.

    python evaluate.py --checkpoint DIR --dataset PATH [--split test] [--masks predicted|gt] [--segmenter DIR]
                       [--iterations 0 2 10] [--icp 60] [--icp-points 2000] [--hypotheses 2]
                       [--min-score 0.2] [--overlays 8] [--out DIR]
    python evaluate.py --results estimates.csv --dataset PATH [--split test] [--out DIR]
    python evaluate.py --segmentation --checkpoint DIR --dataset PATH [--split test] [--overlays 6]
    (--all-regions with either --checkpoint form: every pixel of an object's class is its mask)

``--checkpoint``: a training workdir (``model/``, and ``segmenter/`` for predicted
masks) or a model directory. ``--dataset``: a BOP dataset root (``models/``,
``SPLIT/SCENE/...``; missing ``mask_visib/`` are rendered from the GT poses) or
DenseFusion's ``Linemod_preprocessed`` layout (``data/``, ``models/models_info.yml``;
``--split eval`` uses its ``segnet_results`` masks as given masks). Every frame
goes through segmentation (or the given masks), preparation, estimation and
refinement (and ``--icp N`` ICP iterations against the observed cloud from the largest
refinement count, on ``--icp-points`` points of each model: stage ``"N+icp"``); with
``--hypotheses K`` (0: none) each object's pose is the best of the network's K distinct poses,
each also turned about the model's axes, by its fit to the depth, the stages those of the
chosen one, and detections scoring under ``--min-score`` are lost. Ground-truth instances
without a pose count as failures. With predicted masks every object the model knows is looked
for, and ``detections`` counts the kept ones that are right, and those of objects that are
not in the frame.

Writes ``OUT/results.json``, ``OUT/results.md``, ``OUT/results_bop.csv`` (the BOP19 results
format, the poses of the last stage) and ``OUT/overlays/*.png`` (GT boxes
green, estimates coloured with axes). ``results.json`` schema::

    {"objects": {obj_id: {"symmetric", "instances", "lost",
                          "iterations": {STAGE: {"add_accuracy", "adds_auc", "ar_mssd",
                                             "ar_mspd", "median_error_m"}}}},
     "mean": {STAGE: {"add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"}},   # over objects
     "mean_by_type": {"symmetric"|"nonsymmetric": {STAGE: add_accuracy or null}},
     "median_rotation_error_deg_nonsymmetric", "median_translation_error_m": {STAGE: value or null},
     "iterations": [...], "stages": [STAGE, ...],   # "0", "2", "10" (and "10+icp")
     "icp_iterations", "masks": "predicted"|"gt", "k": 0.1, "frames", "instances", "lost",
     "lost_reasons": {reason: count},
     "detections": {"stage", "kept", "correct", "not_in_frame", "precision", "recall"},
     "verification": {"hypotheses", "turns", "min_score", ...} or null,
     "seconds_per_frame_median": {"segmentation", "preparation", "estimation", "refinement", "total"},
     "refinement_iterations_timed", "overlays": [paths], "checkpoint", "dataset", "split"}

``add_accuracy`` is ADD(-S) < k d (ADD for non-symmetric, ADD-S for symmetric
objects), ``adds_auc`` the ADD-S AUC up to 10 cm, ``ar_mssd`` / ``ar_mspd`` BOP's
average recalls; ``median_error_m`` the median ADD(-S) in metres (null when over
half are lost). Times are medians over frames after one untimed warm-up call (which
compiles); refinement time is for ``max(iterations)`` steps.

With ``--results``: scores a BOP results CSV (mm) instead (ADD(-S), AUC, MSSD, MSPD).

With ``--segmentation``: scores the checkpoint's segmenter alone (a workdir with
``segmenter/`` or a segmenter directory; no pose model needed), on a split that
needs no depth (e.g. LM-O's RGB-only frames: ``--dataset PATH/lmo --split
test_rgb``): per-object IoU, precision, recall and detection rate (IoU >= 0.5 with
the visible mask, instances at least ``--min-visib`` visible) against visible masks
rendered from the GT poses (without depth, occluders that are not annotated count as
visible). Writes ``OUT/segmentation.json``, ``OUT/segmentation.md`` and
``OUT/segmentation/`` (``--overlays`` frames: truth, prediction and error map; the
confusion matrix ``confusion.png``); schema of the JSON in
:func:`ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation`, with ``"one_region"``.

Predicted masks keep each object's most confident connected region only
(:func:`ctxpose_jax.segmentation.semantic.one_region_per_object`: one instance of each
object per frame, as in LineMOD, LM-O and YCB-V); ``--all-regions`` keeps every
pixel of its class (the reference's masks).
"""

import argparse
import pathlib

import ctxpose_jax
from ctxpose_jax.cli import common
from ctxpose_jax.data import bop, linemod, readers
from ctxpose_jax.evaluation import bop_results, predictor_accuracy, segmentation_accuracy, tables
from ctxpose_jax.pose.verification import VerificationConfig
from ctxpose_jax.utils import files


def main(argv=None):
    parser = argparse.ArgumentParser(prog="ctxpose-evaluate", description=__doc__, formatter_class=common.HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {ctxpose_jax.__version__}")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="training workdir or model directory to evaluate")
    source.add_argument("--results", help="BOP results CSV to score")
    parser.add_argument(
        "--segmentation", action="store_true", help="score the checkpoint's segmenter only (no depth needed)"
    )
    parser.add_argument("--dataset", required=True, help="BOP dataset root or Linemod_preprocessed directory")
    parser.add_argument("--split", default="test", help="split directory (BOP) or list (LineMOD)")
    parser.add_argument(
        "--masks",
        default="predicted",
        choices=["predicted", "gt"],
        help="the checkpoint's segmenter, or the dataset's masks",
    )
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 2, 10], help="refinement iterations scored")
    parser.add_argument(
        "--icp",
        type=int,
        default=60,
        metavar="N",
        help="also score N ICP iterations against the observed cloud after the largest refinement count (0: none)",
    )
    parser.add_argument("--icp-points", type=int, default=2000, help="model points per object for ICP and verification")
    parser.add_argument("--hypotheses", type=int, default=VerificationConfig().hypotheses, help="the network's "
                        "distinct poses per object verified against the depth, each also turned about the model's "
                        "axes (0: the network's pose alone, unverified)")  # fmt: skip
    parser.add_argument("--min-score", type=float, default=VerificationConfig().min_score, help="detections whose "
                        "verified pose scores less are lost")  # fmt: skip
    common.add_region_options(parser)
    parser.add_argument(
        "--min-visib",
        type=float,
        default=0.1,
        help="BOP: leave out GT instances less visible than this (BOP's protocol: 0.1)",
    )
    parser.add_argument("--segmenter", default=None, help="with --masks predicted: a segmenter directory (or "
                        "workdir) to use instead of the checkpoint's")  # fmt: skip
    parser.add_argument(
        "--all-regions",
        action="store_true",
        help="an object's mask is every pixel of its class (default: its most confident connected region only)",
    )
    parser.add_argument("--overlays", type=int, default=8, help="overlay pictures for this many frames")
    parser.add_argument("--out", default=None, help="output directory (default: CHECKPOINT/eval_SPLIT)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        return _run(args, parser)
    except (ValueError, OSError) as err:  # a file or directory that cannot be used: one line, no traceback
        common.fail(parser, err)


def _run(args, parser):
    if args.segmentation and args.results:
        parser.error("--segmentation scores a --checkpoint's segmenter, not a results file")

    if args.results:
        scores = bop_results.score_estimates(args.dataset, bop.load_results_csv(args.results), split=args.split)
        table = tables.scores_table(scores)
        print(table)
        if args.out:
            out = pathlib.Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            files.write_json_atomically(out / "results.json", scores)
            files.write_text_atomically(out / "results.md", table)
        return scores

    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.checkpoint) / f"eval_{args.split}"
    if args.segmentation:
        return evaluate_segmentation(
            args.checkpoint,
            args.dataset,
            args.split,
            out,
            args.min_visib,
            args.overlays,
            not args.no_progress,
            not args.all_regions,
        )
    from ctxpose_jax.inference.predictor import Predictor, sample_model_points

    predictor = Predictor.load(
        args.checkpoint, iterations=max(args.iterations), segmenter=args.segmenter, one_region=not args.all_regions
    )
    dataset = readers.open_dataset(
        args.dataset,
        args.split,
        object_ids=predictor.object_ids,
        min_visib_fract=args.min_visib,
        render_missing_masks=True,
    )
    verification = common.verification_of(args)
    model_points = sample_model_points(dataset.model_vertices, args.icp_points) if args.icp or verification else None
    predictor = predictor.replace(icp_iterations=args.icp, model_points=model_points, verification=verification)
    masks = "gt" if isinstance(dataset, linemod.LinemodDataset) and args.split == "eval" else args.masks
    if masks == "predicted" and predictor.segmenter is None:
        raise ValueError(f"{args.checkpoint}: no segmenter for --masks predicted (train one with train.py --stage "
                         "segmenter, give one with --segmenter DIR, or use --masks gt)")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    results = predictor_accuracy.evaluate_predictor(
        predictor,
        dataset,
        args.iterations,
        masks=masks,
        overlay_dir=out / "overlays",
        overlays=args.overlays,
        progress=not args.no_progress,
        results_csv=out / "results_bop.csv",
    )
    results.update(
        checkpoint=str(args.checkpoint), dataset=str(args.dataset), split=args.split, one_region=predictor.one_region
    )
    _write(out, "results", results, tables.results_table(results), f"{len(results['overlays'])} overlays")
    return results


def _write(out: pathlib.Path, name: str, results: dict, table: str, pictures: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    files.write_json_atomically(out / f"{name}.json", results)
    (out / f"{name}.md").write_text(table)
    print(table)
    print(f"wrote {out / f'{name}.json'}, {out / f'{name}.md'} and {pictures}")


def evaluate_segmentation(
    checkpoint, dataset_path, split: str, out: pathlib.Path, min_visib: float = 0.1, pictures: int = 4,
    progress: bool = True, one_region: bool = True,
) -> dict:  # fmt: skip
    """:func:`~ctxpose_jax.evaluation.segmentation_accuracy.score_segmenter`, written to
    ``OUT/segmentation.json``, ``.md`` and ``OUT/segmentation/`` pictures. Returns the results."""
    results = segmentation_accuracy.score_segmenter(
        checkpoint, dataset_path, split, min_visib, out / "segmentation", pictures, progress, one_region
    )
    _write(out, "segmentation", results, tables.segmentation_table(results), f"{len(results['pictures'])} pictures")
    return results
