"""The tables of the evaluators' results (Markdown): per object and mean, as ``evaluate.py`` and
the training reports print them."""

from __future__ import annotations

import math

from ctxpose_jax.evaluation.scores import POSE_SCORES

__all__ = ["percent", "segmentation_table", "scores_table", "results_table"]


def percent(value) -> str:
    """``value`` (a fraction) in percent with one decimal, ``-`` for None."""
    return "-" if value is None else f"{100 * value:.1f}"


def segmentation_table(results: dict) -> str:
    """Per-object table of :func:`~ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation` output."""
    pct = percent
    lines = [
        f"| object | instances | IoU | precision | recall | detected (IoU >= {results['iou_threshold']:g}) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for obj_id, v in results["objects"].items():
        lines.append(
            f"| {obj_id} | {v['instances']} | {pct(v['iou'])} | {pct(v['precision'])} | {pct(v['recall'])} | "
            f"{v['detected']} ({pct(v['detection_rate'])} %) |"
        )
    m = results["mean"]
    lines.append(
        f"| mean | {results['instances']} | {pct(m['iou'])} | {pct(m['precision'])} | {pct(m['recall'])} | "
        f"{pct(m['detection_rate'])} % |"
    )
    lines += [
        "",
        f"Background IoU {pct(results['background_iou'])} %; {results['frames']} frames; detection over the "
        f"instances at least {100 * results['min_visib_fract']:g} % visible.",
    ]
    ap = results.get("mask_ap")
    if ap and ap["ap"] is not None:
        lines.append(
            f"Mask AP (COCO, IoU 0.5:0.95) {pct(ap['ap'])}, AP50 {pct(ap['ap50'])}, AP75 {pct(ap['ap75'])} "
            "(one detection per object and frame, scored by its mean confidence)."
        )
    return "\n".join(lines) + "\n"


def scores_table(scores: dict) -> str:
    """Table of :func:`~ctxpose_jax.evaluation.bop_results.score_estimates` output."""
    columns = [s for s in POSE_SCORES if not s.needs_depth]
    lines = [
        "| object | symmetric | instances | lost | " + " | ".join(s.title for s in columns) + " |",
        "|---|---|---:|---:|" + "---:|" * len(columns),
    ]
    row = lambda name, symmetric, v: (
        f"| {name} | {symmetric} | {v.get('instances', '')} | {v.get('lost', '')} | "
        + " | ".join(f"{100 * v[s.key]:.1f}" for s in columns)
        + " |"
    )
    for obj_id, v in scores["objects"].items():
        lines.append(row(obj_id, "yes" if v["symmetric"] else "no", v))
    lines.append(row("mean", "", scores["mean"]))
    lines.append(row("all", "", scores["all"]))
    return "\n".join(lines) + "\n"


def _detections_line(detections) -> list[str]:
    if not detections or detections["precision"] is None:
        return []
    return [
        "",
        f"Detections kept: {detections['kept']}, of them {detections['correct']} right (ADD(-S) < 0.1 d, "
        f"{detections['stage']}) and {detections['not_in_frame']} of objects not in the frame: precision "
        f"{100 * detections['precision']:.1f} %, recall {100 * detections['recall']:.1f} %.",
    ]


def results_table(results: dict) -> str:
    """The paper's Table I layout: ADD(-S) < 0.1 d per object after each refinement count, and
    BOP's average recalls of the last stage (with VSD and their mean AR where measured)."""
    its = results.get("stages", [str(i) for i in results["iterations"]])
    detail = its[-1] if its[-1].endswith("+icp") else "2" if "2" in its else its[-1]
    title = lambda stage: f"{stage[:-4]} it. + ICP" if stage.endswith("+icp") else f"{stage} it."
    # ADD(-S) for every stage, the other scores for the last (VSD and AR where measured)
    measured = bool(results["objects"]) and all(
        s.key in v["iterations"][detail] for s in POSE_SCORES for v in results["objects"].values()
    )
    bop_keys = [s.key for s in POSE_SCORES[1:] if measured or not s.needs_depth]
    names = {s.key: s.title for s in POSE_SCORES}
    names["adds_auc"] += f" ({title(detail)})"
    lines = [
        "| object | symmetric | instances | lost | "
        + " | ".join(f"ADD(-S), {title(i)}" for i in its)
        + " | "
        + " | ".join(names[key] for key in bop_keys)
        + " |",
        "|---|---|---:|---:|" + "---:|" * (len(its) + len(bop_keys)),
    ]
    pct = lambda v: f"{100 * v:.1f}"
    for obj_id, v in results["objects"].items():
        it = v["iterations"]
        lines.append(
            f"| {obj_id} | {'yes' if v['symmetric'] else 'no'} | {v['instances']} | {v['lost']} | "
            + " | ".join(pct(it[i]["add_accuracy"]) for i in its)
            + " | "
            + " | ".join(pct(it[detail][key]) for key in bop_keys)
            + " |"
        )
    for name, kind in (("symmetric", "symmetric"), ("nonsymmetric", "non-symmetric")):
        by_type = results.get("mean_by_type", {}).get(name)
        if by_type and by_type[its[0]] is not None:
            lines.append(f"| mean, {kind} | | | | " + " | ".join(pct(by_type[i]) for i in its) + " |" * len(bop_keys)
                         + " |")  # fmt: skip
    m = results["mean"]
    lines.append(
        "| mean | | {} | {} | ".format(results["instances"], results["lost"])
        + " | ".join(pct(m[i]["add_accuracy"]) for i in its)
        + " | "
        + " | ".join(pct(m[detail][key]) for key in bop_keys)
        + " |"
    )
    t = results["seconds_per_frame_median"]
    ms = lambda x: "-" if x is None or math.isnan(x) else f"{1000 * x:.1f}"
    rotation = results.get("median_rotation_error_deg_nonsymmetric", {}).get(its[-1])
    translation = results.get("median_translation_error_m", {}).get(its[-1])
    if translation is not None:
        lines += [
            "",
            f"Median errors, {title(its[-1])} (found instances): rotation "
            + ("-" if rotation is None else f"{rotation:.1f} degrees")
            + f" (non-symmetric objects), translation {100 * translation:.2f} cm.",
        ]
    lines += [
        "",
        f"Masks: {results['masks']}; {results['frames']} frames; lost detections count as failures "
        f"({results['lost']} lost: {results['lost_reasons'] or 'none'}).",
        *_detections_line(results.get("detections")),
        "",
        f"Median time per frame (ms): segmentation {ms(t['segmentation'])}, preparation {ms(t['preparation'])}, "
        f"estimation {ms(t['estimation'])}, refinement ({results['refinement_iterations_timed']} it.) "
        f"{ms(t['refinement'])}, total {ms(t['total'])}.",
    ]
    return "\n".join(lines) + "\n"
