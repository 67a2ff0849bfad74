"""Scores 6D pose estimates against a BOP dataset.

    python evaluate.py --dataset PATH --results estimates.csv [--split test] [--out DIR]

``estimates.csv`` is in the BOP results format (scene_id,im_id,obj_id,score,R,t,time;
mm). Prints, and writes to DIR/results.json and DIR/results.md, per object and mean:
ADD(-S) < 0.1 d accuracy (lost detections count as failures), ADD-S AUC (< 10 cm),
and BOP's MSSD / MSPD average recall.
"""

import argparse
import json
import pathlib

from ctxpose_jax import evaluation
from ctxpose_jax.datasets import bop


def to_markdown(scores: dict) -> str:
    lines = ["| object | symmetric | instances | lost | ADD(-S) < 0.1 d | ADD-S AUC | AR MSSD | AR MSPD |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    row = lambda name, s, v: (f"| {name} | {s} | {v.get('instances', '')} | {v.get('lost', '')} | "
                              f"{100 * v['add_accuracy']:.1f} | {100 * v['adds_auc']:.1f} | "
                              f"{100 * v['ar_mssd']:.1f} | {100 * v['ar_mspd']:.1f} |")
    for obj_id, v in scores["objects"].items():
        lines.append(row(obj_id, "yes" if v["symmetric"] else "no", v))
    lines.append(row("mean", "", scores["mean"]))
    lines.append(row("all", "", scores["all"]))
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="BOP dataset root (with models/ and the split)")
    parser.add_argument("--results", required=True, help="BOP results CSV")
    parser.add_argument("--split", default="test", help="split directory under the dataset")
    parser.add_argument("--out", default=None, help="directory for results.json and results.md")
    args = parser.parse_args(argv)
    scores = evaluation.score_estimates(args.dataset, bop.load_results_csv(args.results), split=args.split)
    table = to_markdown(scores)
    print(table)
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(scores, indent=2))
        (out / "results.md").write_text(table)


if __name__ == "__main__":
    main()
