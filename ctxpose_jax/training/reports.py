"""Reports of training and evaluation runs: the markdown tables of ``report.md``,
``segmenter_report.md`` and ``evaluate.py``'s ``results.md``, and the training
curve picture. Scores come from :mod:`ctxpose_jax.evaluation.pose_accuracy`; this module only
lays them out."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.evaluation.pose_accuracy import add_accuracy
from ctxpose_jax.evaluation.tables import percent, segmentation_table

__all__ = [
    "plot_curves",
    "reported_stages",
    "pose_report",
    "segmenter_report",
]


def plot_curves(history: list[dict], path: pathlib.Path) -> None:
    """Training loss and validation distance against the step (first and last step labelled on the
    x axis), drawn with OpenCV."""
    w, h, pad = 800, 300, 40
    image = np.full((h * 2, w, 3), 255, np.uint8)
    for panel, (key, label) in enumerate([("loss", "training loss"), ("val_distance", "validation distance (m)")]):
        pts = [(r["step"], r[key]) for r in history if key in r and np.isfinite(r[key])]
        y0 = panel * h
        cv2.putText(image, label, (pad, y0 + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        cv2.rectangle(image, (pad, y0 + pad), (w - pad, y0 + h - pad // 2), (200, 200, 200), 1)
        if len(pts) < 2:
            continue
        xs, ys = np.array(pts, float).T
        lo, hi = ys.min(), ys.max() if ys.max() > ys.min() else ys.min() + 1
        u = pad + (xs - xs.min()) / max(np.ptp(xs), 1) * (w - 2 * pad)
        v = y0 + h - pad // 2 - (ys - lo) / (hi - lo) * (h - 1.5 * pad)
        cv2.polylines(image, [np.stack([u, v], -1).astype(np.int32)], False, (200, 80, 0), 2)
        cv2.putText(image, f"{hi:.4g}", (2, y0 + pad + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(image, f"{lo:.4g}", (2, y0 + h - pad // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        base = y0 + h - 4
        cv2.putText(image, f"step {int(xs.min())}", (pad, base), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(image, f"{int(xs.max())}", (w - pad - 30, base), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.imwrite(str(path), image)


def reported_stages(config: TrainConfig) -> list[tuple[str, int, str]]:
    """``(key, row of evaluate_split's arrays, column title)`` of each reported pose stage."""
    stages = [(str(i), i, f"{i} it.") for i in config.eval.test_iterations]
    refine, icp = config.optim.refine_iterations, config.eval.test_icp_iterations
    if icp:
        stages.append((f"{refine}+icp", max(config.eval.test_iterations) + 1, f"{refine} it. + ICP"))
    if config.eval.test_hypotheses:
        key, title = (f"{refine}+icp", f"{refine} it. + ICP") if icp else (str(refine), f"{refine} it.")
        row = max(config.eval.test_iterations) + 1 + bool(icp)
        count = 4 * config.eval.test_hypotheses  # each also turned about the model's three axes
        stages.append((f"{key}+verified", row, f"{title}, best of {count} by depth fit"))
    return stages


def pose_report(test: dict, dataset, config: TrainConfig, seconds: dict) -> tuple[str, dict]:
    """``(report.md text, results.json dict)`` of a training run's test evaluation
    (``test``: :func:`ctxpose_jax.evaluation.pose_accuracy.evaluate_split`'s arrays; ``seconds``:
    timings and counts copied into the results)."""
    stages = reported_stages(config)
    results = {"objects": {}, "iterations": list(config.eval.test_iterations), "stages": [k for k, _, _ in stages]}
    header = (
        "| object | symmetric | instances | lost | "
        + " | ".join(f"ADD(-S) < 0.1 d, {title}" for _, _, title in stages)
        + " |"
    )
    rows = [header, "|---|---|---:|---:|" + "---:|" * len(stages)]
    means = {k: [] for k, _, _ in stages}
    for o in dataset.object_ids:
        sel = test["obj_id"] == o
        if not sel.any():
            continue
        sym = o in dataset.symmetric_ids
        err = test["adds" if sym else "add"][:, sel]
        acc = {k: add_accuracy(err[row], test["lost"][sel], dataset.diameters[o]) for k, row, _ in stages}
        for k in acc:
            means[k].append(acc[k])
        results["objects"][int(o)] = {
            "symmetric": sym,
            "instances": int(sel.sum()),
            "lost": int(test["lost"][sel].sum()),
            "accuracy": acc,
        }
        rows.append(
            f"| {o} | {'yes' if sym else 'no'} | {int(sel.sum())} | {int(test['lost'][sel].sum())} | "
            + " | ".join(f"{100 * acc[k]:.1f}" for k in acc)
            + " |"
        )
    mean = {k: float(np.mean(v)) if v else 0.0 for k, v in means.items()}
    by_type = {}
    for name, want in (("symmetric", True), ("nonsymmetric", False)):
        accs = [r["accuracy"] for r in results["objects"].values() if r["symmetric"] == want]
        by_type[name] = {k: float(np.mean([a[k] for a in accs])) if accs else float("nan") for k in means}
        rows.append(
            f"| mean, {name.replace('nons', 'non-s')} | | | | "
            + " | ".join(f"{100 * by_type[name][k]:.1f}" for k in means)
            + " |"
        )
    rows.append("| mean | | | | " + " | ".join(f"{100 * mean[k]:.1f}" for k in means) + " |")
    if config.eval.test_icp_iterations or config.eval.test_hypotheses:
        final, final_row, final_title = stages[-1]
    else:
        i = max(config.eval.test_iterations, key=lambda i: (i == config.optim.refine_iterations, i))
        final, final_row, final_title = str(i), i, f"{i} it."
    found = ~test["lost"]
    nonsym = found & ~np.isin(test["obj_id"], sorted(dataset.symmetric_ids))
    median = lambda x: float(np.median(x)) if x.size else float("nan")
    errors = {
        "median_rotation_error_deg_nonsymmetric": median(test["rotation_error"][final_row][nonsym]),
        "median_translation_error_m": median(test["translation_error"][final_row][found]),
    }
    results["mean"] = mean
    results["mean_by_type"] = by_type
    results["final_stage"] = final
    results.update(errors)
    results.update(seconds)
    points = config.eval.test_model_points or config.pipeline.num_model_points
    icp = (
        f"; ICP: {config.eval.test_icp_iterations} point-to-point iterations against the observed cloud"
        if config.eval.test_icp_iterations
        else ""
    )
    text = "\n".join(
        [
            "# ctxpose-jax training report",
            "",
            f"Mode `{config.model.mode}`, encoder `{config.model.encoder}`, "
            f"data `{config.data.kind}` ({config.data.root}), "
            f"{_steps(seconds.get('steps_trained'), config.optim.steps)} of {config.optim.batch_size}. "
            "Lost detections count as failures. "
            f"Errors on {points} model points per instance{icp}.",
            "",
            *rows,
            "",
            f"mean {100 * mean[final]:.1f} % (symmetric {100 * by_type['symmetric'][final]:.1f} %, non-symmetric "
            f"{100 * by_type['nonsymmetric'][final]:.1f} %; ADD(-S) < 0.1 d, {final_title}, "
            f"mean over objects, held-out split '{config.data.test_split}')",
            "",
            f"Median errors, {final_title} (found instances): rotation "
            f"{errors['median_rotation_error_deg_nonsymmetric']:.1f} degrees (non-symmetric objects), translation "
            f"{100 * errors['median_translation_error_m']:.2f} cm.",
            "",
            f"Training {seconds['train_seconds'] / 60:.1f} min, evaluation {seconds['eval_seconds'] / 60:.1f} min; "
            f"inference {1000 * seconds['inference_seconds_per_instance']:.1f} ms per object "
            f"(batches of {config.optim.batch_size}, {max(config.eval.test_iterations)} iterations"
            f"{', and ICP' if config.eval.test_icp_iterations else ''}).",
            "",
        ]
    )
    return text, results


def _steps(trained, planned: int) -> str:
    """``"N steps"``, or ``"N of M planned steps (the time limit)"`` when the run stopped early."""
    if trained is None or trained >= planned:
        return f"{planned} steps"
    return f"{trained} of {planned} planned steps (the time limit)"


def segmenter_report(results: dict, config: TrainConfig) -> str:
    """The markdown report of :func:`~ctxpose_jax.training.train_segmenter.train_and_evaluate_segmenter`."""
    real = results.get("real_frames") or {}
    trained_on = ""
    if real.get("train"):
        trained_on = (
            f" and {len(real['train'])} labelled real frames of {real['root']} ({100 * real['share']:.0f} % of "
            f"each batch; images {_image_list(real['train'])})"
        )
    lines = [
        "# ctxpose-jax segmenter report",
        "",
        f"{_steps(results.get('steps_trained'), config.segmenter.steps)} of {config.segmenter.batch_size} frames "
        f"at scale {config.segmenter.network.scale}"
        + (f" (crops of {config.segmenter.crop[0]} x {config.segmenter.crop[1]})" if config.segmenter.crop else "")
        + f", data `{config.data.kind}` ({config.data.root}){trained_on}; "
        f"scored at full resolution on the {results['frames']} frames of split '{config.data.test_split}'.",
        "",
        segmentation_table(results),
        f"Mean IoU {percent(results['mean']['iou'])} % over the objects, detection rate "
        f"{percent(results['mean']['detection_rate'])} %.",
        "",
    ]
    if "real" in results:
        lines += [
            f"## Held-out real frames ({len(real['test'])}: images {_image_list(real['test'])})",
            "",
            segmentation_table(results["real"]),
        ]
    lines += [
        f"Training {results['train_seconds'] / 60:.1f} min, evaluation {results['eval_seconds'] / 60:.1f} min.",
        "",
    ]
    return "\n".join(lines)


def _image_list(keys) -> str:
    """``split/scene/image`` keys as ``"test_rgb/2: 38, 61, ..."``, one group per scene."""
    groups = {}
    for split, scene, image in keys:
        groups.setdefault(f"{split}/{scene}", []).append(str(image))
    return "; ".join(f"{where}: {', '.join(ids)}" for where, ids in groups.items())
