"""Evaluates a trained checkpoint on a dataset, or scores a BOP results file.

    python evaluate.py --checkpoint DIR --dataset PATH [--split test] [--masks predicted|gt]
                       [--iterations 0 2 10] [--overlays 8] [--out DIR]
    python evaluate.py --results estimates.csv --dataset PATH [--split test] [--out DIR]

``--checkpoint``: a training workdir (``model/``, and ``segmenter/`` for predicted
masks) or a model directory. ``--dataset``: a BOP dataset root (``models/``,
``SPLIT/SCENE/...``; missing ``mask_visib/`` are rendered from the GT poses) or
DenseFusion's ``Linemod_preprocessed`` layout (``data/``, ``models/models_info.yml``;
``--split eval`` uses its ``segnet_results`` masks as given masks). Every frame
goes through segmentation (or the given masks), preparation, estimation and
refinement; ground-truth instances without a pose count as failures.

Writes ``OUT/results.json``, ``OUT/results.md`` and ``OUT/overlays/*.png`` (GT boxes
green, estimates coloured with axes). ``results.json`` schema::

    {"objects": {obj_id: {"symmetric", "instances", "lost",
                          "iterations": {"0"|"2"|"10": {"add_accuracy", "adds_auc", "ar_mssd",
                                                        "ar_mspd", "median_error_m"}}}},
     "mean": {"0"|"2"|"10": {"add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"}},   # over objects
     "iterations": [...], "masks": "predicted"|"gt", "k": 0.1, "frames", "instances", "lost",
     "lost_reasons": {reason: count},
     "seconds_per_frame_median": {"segmentation", "preparation", "estimation", "refinement", "total"},
     "refinement_iterations_timed", "overlays": [paths], "checkpoint", "dataset", "split"}

``add_accuracy`` is ADD(-S) < k d (ADD for non-symmetric, ADD-S for symmetric
objects), ``adds_auc`` the ADD-S AUC up to 10 cm, ``ar_mssd`` / ``ar_mspd`` BOP's
average recalls; ``median_error_m`` the median ADD(-S) in metres (null when over
half are lost). Times are medians over frames after one untimed warm-up call (which
compiles); refinement time is for ``max(iterations)`` steps.

With ``--results``: scores a BOP results CSV (mm) instead (ADD(-S), AUC, MSSD, MSPD).
"""

import argparse
import json
import math
import pathlib

from ctxpose_jax import evaluation, files
from ctxpose_jax.datasets import bop, linemod


def scores_to_markdown(scores: dict) -> str:
    """Table of :func:`ctxpose_jax.evaluation.score_estimates` output."""
    lines = [
        "| object | symmetric | instances | lost | ADD(-S) < 0.1 d | ADD-S AUC | AR MSSD | AR MSPD |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    row = lambda name, s, v: (
        f"| {name} | {s} | {v.get('instances', '')} | {v.get('lost', '')} | "
        f"{100 * v['add_accuracy']:.1f} | {100 * v['adds_auc']:.1f} | "
        f"{100 * v['ar_mssd']:.1f} | {100 * v['ar_mspd']:.1f} |"
    )
    for obj_id, v in scores["objects"].items():
        lines.append(row(obj_id, "yes" if v["symmetric"] else "no", v))
    lines.append(row("mean", "", scores["mean"]))
    lines.append(row("all", "", scores["all"]))
    return "\n".join(lines) + "\n"


def results_to_markdown(results: dict) -> str:
    """The paper's Table I layout: ADD(-S) < 0.1 d per object after each refinement count."""
    its = results.get("stages", [str(i) for i in results["iterations"]])
    detail = its[-1] if its[-1].endswith("+icp") else "2" if "2" in its else its[-1]
    title = lambda stage: f"{stage[:-4]} it. + ICP" if stage.endswith("+icp") else f"{stage} it."
    lines = [
        "| object | symmetric | instances | lost | "
        + " | ".join(f"ADD(-S), {title(i)}" for i in its)
        + f" | ADD-S AUC ({title(detail)}) | AR MSSD | AR MSPD |",
        "|---|---|---:|---:|" + "---:|" * (len(its) + 3),
    ]
    pct = lambda v: f"{100 * v:.1f}"
    for obj_id, v in results["objects"].items():
        it = v["iterations"]
        lines.append(
            f"| {obj_id} | {'yes' if v['symmetric'] else 'no'} | {v['instances']} | {v['lost']} | "
            + " | ".join(pct(it[i]["add_accuracy"]) for i in its)
            + f" | {pct(it[detail]['adds_auc'])} | {pct(it[detail]['ar_mssd'])} | {pct(it[detail]['ar_mspd'])} |"
        )
    m = results["mean"]
    lines.append(
        "| mean | | {} | {} | ".format(results["instances"], results["lost"])
        + " | ".join(pct(m[i]["add_accuracy"]) for i in its)
        + f" | {pct(m[detail]['adds_auc'])} | {pct(m[detail]['ar_mssd'])} | {pct(m[detail]['ar_mspd'])} |"
    )
    t = results["seconds_per_frame_median"]
    ms = lambda x: "-" if x is None or math.isnan(x) else f"{1000 * x:.1f}"
    lines += [
        "",
        f"Masks: {results['masks']}; {results['frames']} frames; lost detections count as failures "
        f"({results['lost']} lost: {results['lost_reasons'] or 'none'}).",
        "",
        f"Median time per frame (ms): segmentation {ms(t['segmentation'])}, preparation {ms(t['preparation'])}, "
        f"estimation {ms(t['estimation'])}, refinement ({results['refinement_iterations_timed']} it.) "
        f"{ms(t['refinement'])}, total {ms(t['total'])}.",
    ]
    return "\n".join(lines) + "\n"


def open_dataset(path, split: str, object_ids, min_visib_fract: float):
    """A BOP or ``Linemod_preprocessed`` dataset (detected by its layout)."""
    path = pathlib.Path(path)
    if (path / "data").is_dir() and (path / "models" / "models_info.yml").is_file():
        if split not in ("test", "eval", "train"):
            raise SystemExit(f"{path} is a Linemod_preprocessed copy: --split must be test, eval or train")
        present = [o for o in object_ids if (path / "data" / f"{o:02d}").is_dir()]
        return linemod.LinemodDataset(path, split, object_ids=present)
    return bop.BopDataset(
        path, split, object_ids=object_ids, min_visib_fract=min_visib_fract, render_missing_masks=True
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="training workdir or model directory to evaluate")
    source.add_argument("--results", help="BOP results CSV to score")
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
        default=0,
        metavar="N",
        help="also score N ICP iterations against the observed cloud after the largest refinement count",
    )
    parser.add_argument("--icp-points", type=int, default=1000, help="model points per object for ICP")
    parser.add_argument(
        "--min-visib",
        type=float,
        default=0.1,
        help="BOP: leave out GT instances less visible than this (BOP's protocol: 0.1)",
    )
    parser.add_argument("--overlays", type=int, default=8, help="overlay pictures for this many frames")
    parser.add_argument("--out", default=None, help="output directory (default: CHECKPOINT/eval_SPLIT)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    if args.results:
        scores = evaluation.score_estimates(args.dataset, bop.load_results_csv(args.results), split=args.split)
        table = scores_to_markdown(scores)
        print(table)
        if args.out:
            out = pathlib.Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "results.json").write_text(json.dumps(scores, indent=2))
            (out / "results.md").write_text(table)
        return scores

    from ctxpose_jax.predict import Predictor, sample_model_points

    predictor = Predictor.load(args.checkpoint, iterations=max(args.iterations))
    dataset = open_dataset(args.dataset, args.split, predictor.object_ids, args.min_visib)
    if args.icp:
        predictor = predictor.with_icp(args.icp, sample_model_points(dataset.model_vertices, args.icp_points))
    masks = "gt" if isinstance(dataset, linemod.LinemodDataset) and args.split == "eval" else args.masks
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.checkpoint) / f"eval_{args.split}"
    results = evaluation.evaluate_predictor(
        predictor,
        dataset,
        args.iterations,
        masks=masks,
        overlay_dir=out / "overlays",
        overlays=args.overlays,
        progress=not args.no_progress,
    )
    results.update(checkpoint=str(args.checkpoint), dataset=str(args.dataset), split=args.split)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json_atomically(out / "results.json", results)
    table = results_to_markdown(results)
    (out / "results.md").write_text(table)
    print(table)
    print(f"wrote {out / 'results.json'}, {out / 'results.md'} and {len(results['overlays'])} overlays")
    return results


if __name__ == "__main__":
    main()
