"""Scoring a :class:`~ctxpose_jax.inference.predictor.Predictor` on every frame of a dataset:
the accuracy of its poses at each refinement stage, what it lost and why, its time per frame."""

from __future__ import annotations

import pathlib
from collections import defaultdict

import numpy as np

from ctxpose_jax.data import bop
from ctxpose_jax.evaluation import metrics
from ctxpose_jax.evaluation.pose_accuracy import pose_scores
from ctxpose_jax.evaluation.scores import pose_score_keys
from ctxpose_jax.lib3d import symmetry

__all__ = ["evaluate_predictor"]


class _Rows:
    """Per object, the GT and estimated poses of every instance at every iteration."""

    def __init__(self):
        self.rows = defaultdict(lambda: defaultdict(list))

    def add(self, obj_id, R_gt, t_gt, K, lost, Rs, ts, vsd=None):
        r = self.rows[obj_id]
        r["vsd"].append(vsd)
        r["R_gt"].append(R_gt)
        r["t_gt"].append(t_gt)
        r["K"].append(K)
        r["lost"].append(lost)
        r["Rs"].append(Rs)
        r["ts"].append(ts)


def _scores(rows, dataset, stages, k, image_width) -> dict:
    objects = {}
    for obj_id, r in sorted(rows.items()):
        sym = obj_id in dataset.symmetric_ids
        sym_R, sym_t = symmetry.symmetry_transformations(dataset.symmetry_info.get(obj_id, {}), 0.01, 1e-3)
        lost = np.asarray(r["lost"])
        Rs, ts = np.stack(r["Rs"]), np.stack(r["ts"])  # (n, stages, 3, 3), (n, stages, 3)
        last = stages[-1]
        vsd = np.stack(r["vsd"]) if all(v is not None for v in r["vsd"]) else None  # the last stage's
        per_stage = {
            str(stage): pose_scores(
                Rs[:, j],
                ts[:, j],
                np.stack(r["R_gt"]),
                np.stack(r["t_gt"]),
                np.stack(r["K"]),
                lost,
                dataset.model_vertices[obj_id],
                sym,
                sym_R,
                sym_t,
                dataset.diameters[obj_id],
                k,
                image_width,
                vsd if stage == last else None,
            )  # fmt: skip
            for j, stage in enumerate(stages)
        }
        objects[int(obj_id)] = {
            "symmetric": sym,
            "instances": int(len(lost)),
            "lost": int(lost.sum()),
            "iterations": per_stage,
        }
    keys = pose_score_keys()
    mean = {
        str(it): {
            key: float(np.mean([v["iterations"][str(it)][key] for v in objects.values()]))
            for key in keys
            if objects and all(key in v["iterations"][str(it)] for v in objects.values())
        }
        for it in stages
    }
    by_type = {}
    for name, want in (("symmetric", True), ("nonsymmetric", False)):
        of_type = [v["iterations"] for v in objects.values() if v["symmetric"] == want]
        by_type[name] = {
            str(it): float(np.mean([i[str(it)]["add_accuracy"] for i in of_type])) if of_type else None for it in stages
        }
    rotation, translation = {str(it): [] for it in stages}, {str(it): [] for it in stages}
    for obj_id, r in rows.items():
        found = ~np.asarray(r["lost"], bool)
        Rs, ts = np.stack(r["Rs"])[found], np.stack(r["ts"])[found]
        R_gt, t_gt = np.stack(r["R_gt"])[found], np.stack(r["t_gt"])[found]
        for j, it in enumerate(stages):
            translation[str(it)] += np.linalg.norm(ts[:, j] - t_gt, axis=-1).tolist()
            if obj_id not in dataset.symmetric_ids and len(R_gt):
                rotation[str(it)] += np.asarray(metrics.rotation_error(Rs[:, j], R_gt)).tolist()
    median = lambda x: float(np.median(x)) if x else None
    return {
        "objects": objects,
        "mean": mean,
        "mean_by_type": by_type,
        "median_rotation_error_deg_nonsymmetric": {it: median(v) for it, v in rotation.items()},
        "median_translation_error_m": {it: median(v) for it, v in translation.items()},
    }


def evaluate_predictor(
    predictor,
    dataset,
    iterations=(0, 2, 10),
    masks: str = "predicted",
    k: float = 0.1,
    overlay_dir=None,
    overlays: int = 0,
    progress: bool = True,
    results_csv=None,
    vsd: bool = True,
) -> dict:
    """Runs a :class:`~ctxpose_jax.inference.predictor.Predictor` on every frame of ``dataset`` and scores it.

    Per frame, the objects of its ground truth are looked for (``masks="predicted"``:
    the predictor's segmenter; ``"gt"``: the dataset's visible masks); a ground
    truth instance without a pose is a failure, and also counted as ``lost`` with
    its reason. Errors use the dataset's full models, ADD for non-symmetric and
    ADD-S for symmetric objects (< ``k`` diameters), ADD-S AUC up to 10 cm, and
    BOP's MSSD / MSPD average recalls, after each number of refinement
    ``iterations`` (one refinement run to the largest, scored at each) and, when
    the predictor runs ICP, after ICP from the largest (stage ``"N+icp"``).

    ``vsd``: also BOP's VSD of the last stage (:func:`~ctxpose_jax.evaluation.metrics.vsd`, the model
    rendered at both poses; datasets with meshes) and so BOP's average recall ``ar``.

    ``results_csv``: also write the poses of the last stage as a BOP19 results file
    (:func:`~ctxpose_jax.data.bop.write_results_csv`; scene and image ids from the frames'
    BOP or LineMOD paths, the frame's seconds as its time).

    Returns the ``results.json`` dictionary (see ``evaluate.py``).
    """
    import cv2
    from tqdm import tqdm

    from ctxpose_jax.inference import predictor as predict_lib
    from ctxpose_jax.utils import visualization

    if masks not in ("predicted", "gt"):
        raise ValueError(f"masks must be 'predicted' or 'gt', got {masks!r}")
    iterations = sorted(set(int(i) for i in iterations))
    stages = [str(i) for i in iterations] + ([f"{max(iterations)}+icp"] if predictor.icp_iterations else [])
    rows_of = iterations + ([-1] if predictor.icp_iterations else [])
    shown = min(iterations, key=lambda i: (i != 2, i))  # overlays show 2 iterations when scored
    groups = dataset.frame_groups()
    picked = (
        set(np.linspace(0, len(groups) - 1, overlays).round().astype(int).tolist()) if overlays and groups else set()
    )
    extents = {o: visualization.box_extents(v) for o, v in dataset.model_vertices.items()}

    def run(frame, instances):
        ids = list(dict.fromkeys(i.obj_id for i in instances))
        given = {i.obj_id: i.mask for i in instances} if masks == "gt" else None
        # With its own masks the predictor looks for every object it knows: those not in the frame that it
        # reports are false detections.
        wanted = ids if masks == "gt" else sorted(set(ids) | set(predictor.object_ids))
        try:
            return predictor.predict_with_times(frame.rgb, frame.depth, frame.K, wanted, given, max(iterations))
        except ValueError as err:  # an unusable frame: every instance is lost, with the reason
            return [predict_lib.Detection(o, None, None, None, None, f"frame unusable: {err}") for o in ids], None

    vsd_of = _vsd_errors(dataset) if vsd else None
    if groups:  # compile before timing: one untimed call on the first frame
        run(*dataset.frame_instances(groups[0]))
    rows, times, lost_reasons, estimates = _Rows(), [], defaultdict(int), []
    reported = []  # (obj_id, score, in the frame) of every detection the predictor reported with a pose
    width = None
    written = []
    for g, group in enumerate(tqdm(groups, desc="evaluating", unit="frame", disable=not progress)):
        frame, instances = dataset.frame_instances(group)
        width = frame.rgb.shape[1]
        detections, stage = run(frame, instances)
        if stage is not None:
            times.append(stage)
        if results_csv is not None:
            scene_id, im_id = _frame_ids(frame.source, g)
            seconds = stage.total if stage is not None else -1.0
            estimates += [
                bop.Estimate(scene_id, im_id, d.obj_id, d.detection_score, d.rotations[rows_of[-1]],
                             d.translations[rows_of[-1]], seconds)
                for d in detections
                if d.lost is None
            ]  # fmt: skip
        by_id, used = {d.obj_id: d for d in detections}, set()
        present = {i.obj_id for i in instances}
        reported += [(d.obj_id, d.detection_score, d.obj_id in present, g) for d in detections if d.lost is None]
        for inst in instances:
            d = by_id[inst.obj_id]
            reason = d.lost if inst.obj_id not in used else "another instance of the object took the estimate"
            used.add(inst.obj_id)
            if reason is not None:
                lost_reasons[reason.split(" (")[0]] += 1
                Rs, ts = np.tile(np.eye(3), (len(stages), 1, 1)), np.zeros((len(stages), 3))
            else:
                Rs, ts = d.rotations[rows_of], d.translations[rows_of]
            vsd = None
            if vsd_of is not None and dataset.model_mesh(inst.obj_id) is not None:
                vsd = np.ones(len(metrics.VSD_TAUS)) if reason is not None else vsd_of(frame, inst, Rs[-1], ts[-1])
            rows.add(inst.obj_id, inst.R, inst.t, frame.K, reason is not None, Rs, ts, vsd)
        if g in picked and overlay_dir is not None:
            overlay_dir.mkdir(parents=True, exist_ok=True)
            at_shown = [d if d.lost else d._replace(R=d.rotations[shown], t=d.translations[shown]) for d in detections]
            image = visualization.pose_overlay(
                frame.rgb, frame.K, at_shown, extents, dataset.diameters, predictor.names,
                [(i.obj_id, i.R, i.t) for i in instances],
            )  # fmt: skip
            path = overlay_dir / f"{g:05d}_{'_'.join(pathlib.Path(frame.source).parts[-2:])}.png"
            cv2.imwrite(str(path), image[..., ::-1])
            written.append(str(path))
    result = _scores(rows.rows, dataset, stages, k, width or 640)
    result["detections"] = _detections(reported, rows.rows, dataset, stages[-1], k)
    if results_csv is not None:
        bop.write_results_csv(results_csv, estimates)
    stage_names = predict_lib.StageTimes._fields
    median = {n: float(np.median([getattr(t, n) for t in times])) if times else float("nan") for n in stage_names}
    median["total"] = float(np.median([t.total for t in times])) if times else float("nan")
    result.update(
        iterations=iterations,
        stages=stages,
        icp_iterations=predictor.icp_iterations,
        masks=masks,
        k=k,
        frames=len(groups),
        instances=sum(v["instances"] for v in result["objects"].values()),
        lost=sum(v["lost"] for v in result["objects"].values()),
        lost_reasons=dict(lost_reasons),
        seconds_per_frame_median=median,
        refinement_iterations_timed=max(iterations),
        overlays=written,
        verification=None if predictor.verification is None else predictor.verification._asdict(),
    )
    return result


def _vsd_errors(dataset):
    """``(frame, instance, R, t) -> (taus,)`` VSD errors of the estimate ``(R, t)`` of a GT instance."""
    import jax

    from ctxpose_jax.lib3d import render

    errors = jax.jit(metrics.vsd)
    tracers = {}  # one per model, built on first use

    def of(frame, inst, R, t):
        if inst.obj_id not in tracers:
            tracers[inst.obj_id] = render.RayTracer(dataset.model_mesh(inst.obj_id))
        h, w = frame.depth.shape
        depth = lambda R, t: render.object_depth(tracers[inst.obj_id], R, t, frame.K, w, h)
        out = errors(depth(R, t), depth(inst.R, inst.t), frame.depth, frame.K, dataset.diameters[inst.obj_id])
        return np.asarray(out, np.float64)

    return of


def _detections(reported, rows, dataset, stage: str, k: float) -> dict:
    """Precision and recall of the detections the predictor kept (reported with a pose): a
    detection is correct when its object is in the frame and its pose at ``stage`` within ``k``
    diameters (ADD(-S)); a reported object that is not in the frame is a false detection."""
    correct = 0
    for obj_id, r in rows.items():
        error = metrics.adds if obj_id in dataset.symmetric_ids else metrics.add
        points, bound = dataset.model_vertices[obj_id], k * dataset.diameters[obj_id]
        for n in np.flatnonzero(~np.asarray(r["lost"], bool)):
            pose = (np.asarray(r["Rs"][n])[-1], np.asarray(r["ts"][n])[-1])
            correct += float(error(*pose, r["R_gt"][n], r["t_gt"][n], points)) < bound
    instances = sum(len(r["lost"]) for r in rows.values())
    kept = len(reported)
    return {
        "stage": stage,
        "kept": kept,
        "correct": int(correct),
        "not_in_frame": int(sum(1 for _, _, present, _ in reported if not present)),
        "precision": correct / kept if kept else None,
        "recall": correct / instances if instances else None,
    }


def _frame_ids(source: str, index: int) -> tuple[int, int]:
    """``(scene_id, im_id)`` of a frame from its BOP (``.../000002/000003``) or LineMOD
    (``.../data/01/0004``) source path; ``(0, index)`` for any other."""
    parts = pathlib.PurePath(source).parts[-2:]
    if len(parts) == 2 and all(p.isdigit() for p in parts):
        return int(parts[0]), int(parts[1])
    return 0, index
