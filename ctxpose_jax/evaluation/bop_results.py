"""Scoring a BOP19 results file (``scene_id,im_id,obj_id,score,R,t,time``, mm) against a
BOP dataset's ground truth, with the metrics of :func:`~ctxpose_jax.evaluation.pose_accuracy.pose_scores`."""

from __future__ import annotations

import pathlib
from collections import defaultdict

import numpy as np

from ctxpose_jax.data import bop
from ctxpose_jax.evaluation.pose_accuracy import pose_scores
from ctxpose_jax.evaluation.scores import pose_score_keys

__all__ = ["score_estimates"]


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
        stacked = {n: np.stack(rows[n]) for n in ("R_est", "t_est", "R_gt", "t_gt", "K")}
        scores = pose_scores(
            stacked["R_est"], stacked["t_est"], stacked["R_gt"], stacked["t_gt"], stacked["K"],
            np.asarray(rows["lost"]), bop.load_model_points(models_dir, obj_id), info.symmetric,
            info.sym_R, info.sym_t, info.diameter, k, image_width,
        )  # fmt: skip
        scores.pop("median_error_m")
        objects[obj_id] = {
            "symmetric": info.symmetric,
            "instances": len(rows["lost"]),
            "lost": int(np.sum(rows["lost"])),
            **scores,
        }
    keys = pose_score_keys(with_depth=False)
    n = {o: v["instances"] for o, v in objects.items()}
    total = sum(n.values())
    mean = {key: float(np.mean([v[key] for v in objects.values()])) if objects else 0.0 for key in keys}
    everything = {key: float(sum(v[key] * n[o] for o, v in objects.items()) / max(total, 1)) for key in keys}
    everything.update(instances=total, lost=sum(v["lost"] for v in objects.values()))
    return {"objects": objects, "mean": mean, "all": everything}
