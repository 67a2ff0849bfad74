"""Scoring pose estimates against a BOP dataset's ground truth.

Protocol (LineMOD, as the paper's Table I): ADD for non-symmetric and ADD-S for
symmetric objects, a pose is correct when the error is below ``k`` times the
object diameter (``k = 0.1``). Unlike the reference DenseFusion evaluation, a
ground-truth instance without an estimate (a lost detection) is counted as a
failure, and also reported separately. Also reported: the ADD-S AUC up to 10 cm
(YCB-Video) and BOP's average recalls of MSSD and MSPD.
"""

from __future__ import annotations

import pathlib
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax import metrics
from ctxpose_jax.datasets import bop

__all__ = ["score_estimates", "evaluate_predictor"]

# BOP 2019+ thresholds: MSSD at 5 % .. 50 % of the diameter, MSPD at 5 .. 50 px
# (for 640 px wide images).
MSSD_FRACTIONS = np.arange(0.05, 0.51, 0.05)
MSPD_PIXELS = np.arange(5, 51, 5)


def _models_dir(dataset: pathlib.Path) -> pathlib.Path:
    for name in ("models_eval", "models"):
        if (dataset / name / "models_info.json").is_file():
            return dataset / name
    raise bop.BopFormatError(f"{dataset}: no models_eval/ or models/ with models_info.json")


def score_estimates(
    dataset, estimates: list[bop.Estimate], split: str = "test", k: float = 0.1, image_width: int = 640
) -> dict:
    """Scores estimates against every GT instance of ``dataset/split``.

    When several estimates exist for one (scene, image, object), the highest-scored
    one is used for the first GT instance of that object (LineMOD has one
    instance per object and image).

    Returns:
      ``{"objects": {obj_id: {...}}, "mean": {...}, "all": {...}}`` where each
      entry has ``instances``, ``lost``, ``add_accuracy`` (ADD(-S) < k d),
      ``adds_auc``, ``ar_mssd``, ``ar_mspd``; ``mean`` averages over objects and
      ``all`` over instances.
    """
    dataset = pathlib.Path(dataset)
    split_dir = dataset / split
    if not split_dir.is_dir():
        raise bop.BopFormatError(f"{split_dir}: split directory not found")
    models_dir = _models_dir(dataset)
    infos = bop.load_models_info(models_dir)
    best = {}
    for e in estimates:
        key = (e.scene_id, e.im_id, e.obj_id)
        if key not in best or e.score > best[key].score:
            best[key] = e

    per_object = defaultdict(lambda: defaultdict(list))
    for scene_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        scene_id = int(scene_dir.name)
        gt = bop.load_scene_gt(scene_dir)
        cameras = bop.load_scene_camera(scene_dir)
        for im_id, instances in gt.items():
            seen = set()
            for inst in instances:
                obj_id = inst["obj_id"]
                if obj_id in seen:
                    continue
                seen.add(obj_id)
                if obj_id not in infos:
                    raise bop.BopFormatError(
                        f"{scene_dir / 'scene_gt.json'}: image {im_id} has object {obj_id} "
                        f"missing from {models_dir / 'models_info.json'}"
                    )
                rows = per_object[obj_id]
                est = best.get((scene_id, im_id, obj_id))
                rows["lost"].append(est is None)
                rows["R_gt"].append(inst["R"])
                rows["t_gt"].append(inst["t"])
                rows["K"].append(cameras[im_id]["K"])
                rows["R_est"].append(np.eye(3) if est is None else est.R)
                rows["t_est"].append(np.zeros(3) if est is None else est.t)

    objects = {}
    for obj_id, rows in sorted(per_object.items()):
        info = infos[obj_id]
        pts = jnp.asarray(bop.load_model_points(models_dir, obj_id), jnp.float32)
        lost = np.asarray(rows["lost"])
        R_est, t_est, R_gt, t_gt = (
            jnp.asarray(np.stack(rows[n]), jnp.float32) for n in ("R_est", "t_est", "R_gt", "t_gt")
        )
        error_fn = metrics.adds if info.symmetric else metrics.add
        err = np.where(lost, np.inf, np.asarray(error_fn(R_est, t_est, R_gt, t_gt, pts)))
        adds = np.where(lost, np.inf, np.asarray(metrics.adds(R_est, t_est, R_gt, t_gt, pts)))
        sym = (jnp.asarray(info.sym_R, jnp.float32), jnp.asarray(info.sym_t, jnp.float32))
        mssd = np.where(lost, np.inf, np.asarray(metrics.mssd(R_est, t_est, R_gt, t_gt, pts, *sym)))
        K = jnp.asarray(rows["K"][0], jnp.float32)
        mspd = np.where(lost, np.inf, np.asarray(metrics.mspd(R_est, t_est, R_gt, t_gt, K, pts, *sym)))
        objects[obj_id] = {
            "symmetric": info.symmetric,
            "instances": int(len(lost)),
            "lost": int(lost.sum()),
            "add_accuracy": float(np.mean(err < k * info.diameter)),
            "adds_auc": float(metrics.auc(jnp.asarray(adds), 0.1)),
            "ar_mssd": float(np.mean([np.mean(mssd < f * info.diameter) for f in MSSD_FRACTIONS])),
            "ar_mspd": float(np.mean([np.mean(mspd < p * image_width / 640) for p in MSPD_PIXELS])),
        }
    keys = ["add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"]
    n = {o: v["instances"] for o, v in objects.items()}
    total = sum(n.values())
    mean = {key: float(np.mean([v[key] for v in objects.values()])) if objects else 0.0 for key in keys}
    everything = {key: float(sum(v[key] * n[o] for o, v in objects.items()) / max(total, 1)) for key in keys}
    everything.update(instances=total, lost=sum(v["lost"] for v in objects.values()))
    return {"objects": objects, "mean": mean, "all": everything}


class _Rows:
    """Per object, the GT and estimated poses of every instance at every iteration."""

    def __init__(self):
        self.rows = defaultdict(lambda: defaultdict(list))

    def add(self, obj_id, R_gt, t_gt, K, lost, Rs, ts):
        r = self.rows[obj_id]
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
        pts = jnp.asarray(dataset.model_vertices[obj_id], jnp.float32)
        sym_R, sym_t = metrics.symmetry_transformations(dataset.symmetry_info.get(obj_id, {}), 0.01, 1e-3)
        sym_R, sym_t = jnp.asarray(sym_R, jnp.float32), jnp.asarray(sym_t, jnp.float32)
        lost = np.asarray(r["lost"])
        R_gt, t_gt = (jnp.asarray(np.stack(r[n]), jnp.float32) for n in ("R_gt", "t_gt"))
        Rs, ts = np.stack(r["Rs"]), np.stack(r["ts"])  # (n, I, 3, 3), (n, I, 3)
        diameter = dataset.diameters[obj_id]
        per_iteration = {}
        for j, it in enumerate(stages):
            R_est, t_est = jnp.asarray(Rs[:, j], jnp.float32), jnp.asarray(ts[:, j], jnp.float32)
            fail = lambda e: np.where(lost, np.inf, np.asarray(e))
            err = fail((metrics.adds if sym else metrics.add)(R_est, t_est, R_gt, t_gt, pts))
            adds = fail(metrics.adds(R_est, t_est, R_gt, t_gt, pts))
            mssd = fail(metrics.mssd(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t))
            K = jnp.asarray(np.stack(r["K"]), jnp.float32)
            mspd = fail(
                jax.vmap(metrics.mspd, in_axes=(0, 0, 0, 0, 0, None, None, None))(
                    R_est, t_est, R_gt, t_gt, K, pts, sym_R, sym_t
                )
            )
            per_iteration[str(it)] = {
                "add_accuracy": float(np.mean(err < k * diameter)),
                "adds_auc": float(metrics.auc(jnp.asarray(adds), 0.1)),
                "ar_mssd": float(np.mean([np.mean(mssd < f * diameter) for f in MSSD_FRACTIONS])),
                "ar_mspd": float(np.mean([np.mean(mspd < p * image_width / 640) for p in MSPD_PIXELS])),
                "median_error_m": float(np.median(err)) if np.isfinite(np.median(err)) else None,
            }
        objects[int(obj_id)] = {
            "symmetric": sym,
            "instances": int(len(lost)),
            "lost": int(lost.sum()),
            "iterations": per_iteration,
        }
    keys = ["add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"]
    mean = {
        str(it): {
            key: float(np.mean([v["iterations"][str(it)][key] for v in objects.values()])) if objects else 0.0
            for key in keys
        }
        for it in stages
    }
    return {"objects": objects, "mean": mean}


def evaluate_predictor(
    predictor,
    dataset,
    iterations=(0, 2, 10),
    masks: str = "predicted",
    k: float = 0.1,
    overlay_dir=None,
    overlays: int = 0,
    progress: bool = True,
) -> dict:
    """Runs a :class:`~ctxpose_jax.predict.Predictor` on every frame of ``dataset`` and scores it.

    Per frame, the objects of its ground truth are looked for (``masks="predicted"``:
    the predictor's segmenter; ``"gt"``: the dataset's visible masks); a ground
    truth instance without a pose is a failure, and also counted as ``lost`` with
    its reason. Errors use the dataset's full models, ADD for non-symmetric and
    ADD-S for symmetric objects (< ``k`` diameters), ADD-S AUC up to 10 cm, and
    BOP's MSSD / MSPD average recalls, after each number of refinement
    ``iterations`` (one refinement run to the largest, scored at each) and, when
    the predictor runs ICP, after ICP from the largest (stage ``"N+icp"``).

    Returns the ``results.json`` dictionary (see ``evaluate.py``).
    """
    import cv2
    from tqdm import tqdm

    from ctxpose_jax import predict as predict_lib
    from ctxpose_jax import visualization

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
        try:
            return predictor.predict_with_times(frame.rgb, frame.depth, frame.K, ids, given, max(iterations))
        except ValueError as err:  # an unusable frame: every instance is lost, with the reason
            return [predict_lib.Detection(o, None, None, None, None, f"frame unusable: {err}") for o in ids], None

    if groups:  # compile before timing: one untimed call on the first frame
        run(*dataset.frame_instances(groups[0]))
    rows, times, lost_reasons = _Rows(), [], defaultdict(int)
    width = None
    written = []
    for g, group in enumerate(tqdm(groups, desc="evaluating", unit="frame", disable=not progress)):
        frame, instances = dataset.frame_instances(group)
        width = frame.rgb.shape[1]
        detections, stage = run(frame, instances)
        if stage is not None:
            times.append(stage)
        by_id, used = {d.obj_id: d for d in detections}, set()
        for inst in instances:
            d = by_id[inst.obj_id]
            reason = d.lost if inst.obj_id not in used else "another instance of the object took the estimate"
            used.add(inst.obj_id)
            if reason is not None:
                lost_reasons[reason.split(" (")[0]] += 1
                Rs, ts = np.tile(np.eye(3), (len(stages), 1, 1)), np.zeros((len(stages), 3))
            else:
                Rs, ts = d.rotations[rows_of], d.translations[rows_of]
            rows.add(inst.obj_id, inst.R, inst.t, frame.K, reason is not None, Rs, ts)
        if g in picked and overlay_dir is not None:
            overlay_dir.mkdir(parents=True, exist_ok=True)
            at_shown = [d if d.lost else d._replace(R=d.rotations[shown], t=d.translations[shown]) for d in detections]
            image = predict_lib.overlay(
                frame.rgb, frame.K, at_shown, extents, dataset.diameters, [(i.obj_id, i.R, i.t) for i in instances]
            )
            path = overlay_dir / f"{g:05d}_{'_'.join(pathlib.Path(frame.source).parts[-2:])}.png"
            cv2.imwrite(str(path), image[..., ::-1])
            written.append(str(path))
    result = _scores(rows.rows, dataset, stages, k, width or 640)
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
    )
    return result
