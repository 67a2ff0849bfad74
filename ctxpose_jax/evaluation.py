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

import jax.numpy as jnp
import numpy as np

from ctxpose_jax import metrics
from ctxpose_jax.datasets import bop

__all__ = ["score_estimates"]

# BOP 2019+ thresholds: MSSD at 5 % .. 50 % of the diameter, MSPD at 5 .. 50 px
# (for 640 px wide images).
MSSD_FRACTIONS = np.arange(0.05, 0.51, 0.05)
MSPD_PIXELS = np.arange(5, 51, 5)


def _models_dir(dataset: pathlib.Path) -> pathlib.Path:
    for name in ("models_eval", "models"):
        if (dataset / name / "models_info.json").is_file():
            return dataset / name
    raise bop.BopFormatError(f"{dataset}: no models_eval/ or models/ with models_info.json")


def score_estimates(dataset, estimates: list[bop.Estimate], split: str = "test", k: float = 0.1,
                    image_width: int = 640) -> dict:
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
                    raise bop.BopFormatError(f"{scene_dir / 'scene_gt.json'}: image {im_id} has object {obj_id} "
                                             f"missing from {models_dir / 'models_info.json'}")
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
        R_est, t_est, R_gt, t_gt = (jnp.asarray(np.stack(rows[n]), jnp.float32) for n in ("R_est", "t_est", "R_gt", "t_gt"))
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
