"""Learning curves: held-out accuracy and errors against training minutes.

Trains one variant of a config and, at each of the given training-time marks,
stops, evaluates the best checkpoint so far on the held-out split and resumes
(``train_and_evaluate`` resumes exactly from its checkpoints, so the marks cut one
run, they do not restart it). Per mark it records the held-out ADD(-S) < 0.1 d
(mean, symmetric, non-symmetric), the median rotation error of the non-symmetric
objects, the median translation error, and the training loss and distance
(medians over the last 100 steps). Variants accumulate in
``benchmarks/results/learning_curve.json`` (keyed by ``--name``) and are drawn, one
line per variant, in ``benchmarks/results/learning_curve.png``.

    python benchmarks/learning_curve.py --name baseline --minutes 5 10 20
    python benchmarks/learning_curve.py --name coords --minutes 5 10 20 \\
        --set model.centre_points=True --set model.dense_coordinates=True

The minutes are training time as the loop measures it (compilation included;
evaluation excluded). Run it with both cores to itself: variants are compared
only within runs on the same machine.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import statistics

import cv2
import numpy as np

from ctxpose_jax import config as config_lib
from ctxpose_jax.configs import load_config
from ctxpose_jax.training.train_pose import train_and_evaluate

import common

PLOT_COLOURS = [(200, 80, 0), (0, 140, 255), (40, 160, 40), (180, 0, 180), (0, 0, 200), (120, 120, 0), (90, 90, 90)]


def _training_medians(workdir: pathlib.Path) -> dict:
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    last = records[-100:]
    return {
        "step": records[-1]["step"] if records else 0,
        "train_loss": statistics.median(r["loss"] for r in last) if last else float("nan"),
        "train_distance": statistics.median(r["estimator_distance"] for r in last) if last else float("nan"),
    }


def run_variant(config, workdir: pathlib.Path, minutes: list[float]) -> list[dict]:
    points = []
    for mark in minutes:
        results = train_and_evaluate(config._replace(max_train_minutes=mark), workdir)
        final = results["final_stage"]
        point = {
            "minutes": results["train_seconds"] / 60,
            "mark": mark,
            **_training_medians(workdir),
            "mean": results["mean"][final],
            "symmetric": results["mean_by_type"]["symmetric"][final],
            "nonsymmetric": results["mean_by_type"]["nonsymmetric"][final],
            "stage": final,
            "median_rotation_error_deg_nonsymmetric": results["median_rotation_error_deg_nonsymmetric"],
            "median_translation_error_m": results["median_translation_error_m"],
        }
        print(json.dumps(point), flush=True)
        points.append(point)
    return points


def plot(variants: dict, path: pathlib.Path) -> None:
    """Two panels against training minutes: mean and non-symmetric accuracy (%)."""
    w, h, pad = 900, 320, 50
    image = np.full((2 * h, w, 3), 255, np.uint8)
    all_minutes = [p["minutes"] for v in variants.values() for p in v["points"]] or [1.0]
    x_max = max(all_minutes)
    for panel, key in enumerate(("mean", "nonsymmetric")):
        y0 = panel * h
        cv2.putText(
            image,
            f"held-out ADD(-S) < 0.1 d, {key} (%) vs training minutes",
            (pad, y0 + 25),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (0, 0, 0),
            1,
        )
        cv2.rectangle(image, (pad, y0 + pad), (w - pad, y0 + h - pad // 2), (200, 200, 200), 1)
        for frac in (0.0, 0.5, 1.0):
            v = int(y0 + h - pad // 2 - frac * (h - 1.5 * pad))
            cv2.putText(image, f"{100 * frac:.0f}", (8, v + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(image, f"{x_max:.0f} min", (w - pad - 40, y0 + h - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        for k, (name, variant) in enumerate(sorted(variants.items())):
            colour = PLOT_COLOURS[k % len(PLOT_COLOURS)]
            pts = [(0.0, 0.0)] + [(p["minutes"], p[key]) for p in variant["points"]]
            u = [pad + m / x_max * (w - 2 * pad) for m, _ in pts]
            v = [y0 + h - pad // 2 - a * (h - 1.5 * pad) for _, a in pts]
            cv2.polylines(image, [np.stack([u, v], -1).astype(np.int32)], False, colour, 2)
            if panel == 0:
                cv2.putText(image, name, (w - 220, y0 + pad + 18 * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    cv2.imwrite(str(path), image)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="demo")
    parser.add_argument("--name", required=True, help="variant name (key in the JSON, line in the plot)")
    parser.add_argument("--minutes", type=float, nargs="+", default=[5.0, 10.0, 20.0])
    parser.add_argument("--set", action="append", default=[], metavar="PART.FIELD=VALUE")
    parser.add_argument("--workdir", default=None, help="default: workdir/curves/NAME (started afresh)")
    parser.add_argument("--keep", action="store_true", help="resume an existing workdir instead of starting afresh")
    args = parser.parse_args()
    config = load_config(args.config)
    config = config._replace(progress=False, eval=config.eval._replace(test_iterations=(0, 2)))
    for assignment in args.set:
        config = config_lib.parse_override(config, assignment)
    workdir = pathlib.Path(args.workdir or f"workdir/curves/{args.name}")
    if workdir.exists() and not args.keep:
        shutil.rmtree(workdir)
    points = run_variant(config, workdir, sorted(args.minutes))
    path = common.RESULTS / "learning_curve.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    variants = previous.get("variants", {})
    variants[args.name] = {"config": args.config, "overrides": args.set, "points": points, "machine": common.machine()}
    common.save("learning_curve", {"variants": variants})
    plot(variants, common.RESULTS / "learning_curve.png")


if __name__ == "__main__":
    main()
