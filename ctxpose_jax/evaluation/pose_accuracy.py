"""The accuracy of pose estimates: the per-object scores of a set of poses, and the
evaluation of the pose networks on a dataset split.

Protocol (LineMOD, as the paper's Table I): ADD for non-symmetric and ADD-S for
symmetric objects, a pose is correct when the error is below ``k`` times the
object diameter (``k = 0.1``). Unlike the reference DenseFusion evaluation, a
ground-truth instance without an estimate (a lost detection) is counted as a
failure, and also reported separately. Also reported: the ADD-S AUC up to 10 cm
(YCB-Video) and BOP's average recalls of MSSD and MSPD.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.data import input_pipeline
from ctxpose_jax.evaluation import metrics
from ctxpose_jax.lib3d import icp
from ctxpose_jax.models import PoseBatch, PoseModel
from ctxpose_jax.pose import losses
from ctxpose_jax.pose import verification as verification_lib

__all__ = [
    "eval_step",
    "add_accuracy",
    "pose_scores",
    "evaluation_batches",
    "evaluate_split",
]

# BOP 2019+ thresholds: MSSD at 5 % .. 50 % of the diameter, MSPD at 5 .. 50 px
# (for 640 px wide images).
MSSD_FRACTIONS = np.arange(0.05, 0.51, 0.05)
MSPD_PIXELS = np.arange(5, 51, 5)
# VSD: an estimate is correct for a tolerance tau when its error is below each of these.
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)


def _adds_by_tree(R_est, t_est, R_gt, t_gt, pts) -> np.ndarray:
    """``(n,)`` ADD-S of ``n`` poses as :func:`ctxpose_jax.evaluation.metrics.adds` defines it
    (each GT-posed point to its nearest estimated point), by a k-d tree (SciPy's, as the BOP
    toolkit's ``adi``): exact, and ``O(V log V)`` a pose where the pairwise distances of a
    model's ``V`` vertices are ``O(V^2)``."""
    from scipy.spatial import cKDTree

    R_est, t_est, R_gt, t_gt, pts = (np.asarray(x, np.float64) for x in (R_est, t_est, R_gt, t_gt, pts))
    out = np.empty(len(R_est))
    for i in range(len(R_est)):  # relative to the GT translation, as metrics.adds
        gt, est = pts @ R_gt[i].T, pts @ R_est[i].T + (t_est[i] - t_gt[i])
        out[i] = cKDTree(est).query(gt, k=1)[0].mean()
    return out


def add_accuracy(errors, lost, diameter: float, k: float = 0.1) -> float:
    """The fraction of instances whose ADD(-S) ``errors`` are below ``k`` diameters;
    ``lost`` instances (no estimate) count as failures."""
    errors, lost = np.asarray(errors), np.asarray(lost, bool)
    return float(np.mean((errors < k * diameter) & ~lost)) if errors.size else 0.0


def pose_scores(R_est, t_est, R_gt, t_gt, K, lost, points, symmetric: bool, sym_R, sym_t, diameter: float,
                k: float = 0.1, image_width: int = 640, vsd_errors=None) -> dict:  # fmt: skip
    """The scores of one object's ``n`` estimates: the one scoring function of
    :func:`score_estimates`, :func:`evaluate_predictor` and the training report.

    Args:
      R_est, t_est, R_gt, t_gt: ``(n, 3, 3)``, ``(n, 3)`` poses (metres).
      K: ``(n, 3, 3)`` cameras; lost: ``(n,)`` instances without an estimate (failures).
      points: ``(V, 3)`` model vertices (metres); symmetric: ADD-S instead of ADD.
      sym_R, sym_t: ``(S, 3, 3)``, ``(S, 3)`` the object's symmetries (for MSSD / MSPD).
      diameter: metres; k: the ADD(-S) threshold in diameters.
      vsd_errors: ``(n, len(metrics.VSD_TAUS))`` VSD errors of the estimates
        (:func:`ctxpose_jax.evaluation.metrics.vsd`), where the frames' depth and the model's
        mesh are at hand.

    Returns:
      ``add_accuracy`` (ADD(-S) < k d), ``adds_auc`` (ADD-S AUC up to 10 cm),
      ``ar_mssd``, ``ar_mspd`` (BOP's average recalls) and ``median_error_m`` (the
      median ADD(-S), None when over half are lost); with ``vsd_errors`` also ``ar_vsd`` and
      ``ar``, BOP's average recall (the mean of the three).
    """
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    R_est, t_est, R_gt, t_gt, K, pts = map(f32, (R_est, t_est, R_gt, t_gt, K, points))
    sym_R, sym_t = f32(sym_R), f32(sym_t)
    lost = np.asarray(lost, bool)
    fail = lambda e: np.where(lost, np.inf, np.asarray(e))
    adds = fail(_adds_by_tree(R_est, t_est, R_gt, t_gt, pts))
    err = adds if symmetric else fail(metrics.add(R_est, t_est, R_gt, t_gt, pts))
    mssd = fail(metrics.mssd(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t))
    per_camera_mspd = jax.vmap(metrics.mspd, in_axes=(0, 0, 0, 0, 0, None, None, None))
    mspd = fail(per_camera_mspd(R_est, t_est, R_gt, t_gt, K, pts, sym_R, sym_t))
    median = float(np.median(err))
    scores = {
        "add_accuracy": add_accuracy(err, lost, diameter, k),
        "adds_auc": float(metrics.auc(jnp.asarray(adds), 0.1)),
        "ar_mssd": float(np.mean([np.mean(mssd < f * diameter) for f in MSSD_FRACTIONS])),
        "ar_mspd": float(np.mean([np.mean(mspd < p * image_width / 640) for p in MSPD_PIXELS])),
        "median_error_m": median if np.isfinite(median) else None,
    }
    if vsd_errors is not None:
        vsd = np.where(lost[:, None], 1.0, np.asarray(vsd_errors, np.float64))
        scores["ar_vsd"] = float(np.mean([np.mean(vsd < th) for th in VSD_THRESHOLDS]))
        scores["ar"] = (scores["ar_vsd"] + scores["ar_mssd"] + scores["ar_mspd"]) / 3
    return scores


def evaluation_batches(dataset, pipeline: input_pipeline.PipelineConfig, batch_size: int, seed: int):
    """Every instance of ``dataset`` once, in order: ``(indices, Batch)`` pairs (lost
    instances and the last batch's padding are rows with ``valid`` False)."""
    for start in range(0, len(dataset), batch_size):
        idx = list(range(start, min(start + batch_size, len(dataset))))
        samples = [dataset.sample(i, pipeline, np.random.default_rng([seed, i])) for i in idx]
        samples += [input_pipeline.Lost(0, "padding")] * (batch_size - len(idx))
        yield idx, input_pipeline.stack_samples(samples, pipeline)


@functools.lru_cache(maxsize=8)
def _jitted_eval(model, iterations: int, icp_iterations: int, icp_from: int, verification=None):
    """One compiled evaluation step per model and stage list (validations reuse it)."""
    return jax.jit(
        functools.partial(
            eval_step,
            model=model,
            iterations=iterations,
            icp_iterations=icp_iterations,
            icp_from=icp_from,
            verification=verification,
        )
    )


def evaluate_split(model, params, dataset, pipeline: input_pipeline.PipelineConfig, iterations: int,
                   batch_size: int = 8, seed: int = 0, icp_iterations: int = 0, icp_from: int = 0,
                   verification: verification_lib.VerificationConfig | None = None) -> dict:  # fmt: skip
    """Errors of a pose model on every instance of ``dataset`` after 0..``iterations``
    refinement steps, with ``icp_iterations`` after ICP from ``icp_from`` refinements,
    and with ``verification`` the verified pose (:func:`eval_step`, jitted once per stage list).

    ``pipeline`` prepares the samples (``augment`` off; its ``num_model_points`` are
    the points ICP, the fit score and the errors use; its ``fit_window`` is set to
    ``verification.window``), ``seed`` their point choices.

    Returns per instance arrays: ``obj_id``, ``lost``, ``add``/``adds``/``train_distance``/
    ``rotation_error`` (degrees)/``translation_error`` (metres) of shape ``(stages, n)``,
    with ``verification`` ``score`` ``(n,)`` (the verified pose's fit score), and
    ``seconds_per_instance`` of the jitted call (batches after the first, which
    compiles; NaN with a single batch).
    """
    if verification is not None:
        pipeline = pipeline._replace(fit_window=verification.window)
    fn = _jitted_eval(model, iterations, icp_iterations, icp_from, verification)
    out = {"add": [], "adds": [], "train_distance": [], "rotation_error": [], "translation_error": []}
    if verification is not None:
        out["score"] = []
    obj_ids, lost, seconds, timed = [], [], 0.0, 0
    for b, (idx, batch) in enumerate(evaluation_batches(dataset, pipeline, batch_size, seed)):
        start = time.perf_counter()
        result = jax.device_get(fn(params, batch))
        if b > 0:  # the first call compiles
            seconds += time.perf_counter() - start
            timed += batch_size
        n = len(idx)
        for k in out:
            out[k].append(np.asarray(result[k])[..., :n])
        obj_ids += [dataset.object_ids[o] for o in batch.obj[:n]]
        lost += list(~batch.valid[:n])
    res = {k: np.concatenate(v, axis=-1) for k, v in out.items()}
    res.update(
        obj_id=np.array(obj_ids),
        lost=np.array(lost, bool),
        seconds_per_instance=seconds / timed if timed else float("nan"),
    )
    return res


def eval_step(
    params,
    batch: input_pipeline.Batch,
    *,
    model: PoseModel,
    iterations: int,
    icp_iterations: int = 0,
    icp_from: int = 0,
    verification: verification_lib.VerificationConfig | None = None,
):
    """Poses after 0..``iterations`` refinement steps (and ICP, and verification) and their errors.

    Returns a dict of ``(stages, B)`` arrays: ``add`` (ADD), ``adds`` (ADD-S, BOP
    direction) and ``train_distance`` (the reference's validation distance: ADD,
    or for symmetric objects the nearest-point distance), all on the batch's model
    points; ``rotation_error`` (degrees) and ``translation_error`` (metres) against
    the ground truth; and ``R``, ``t`` of the poses. Stage ``k <= iterations`` is
    the pose after ``k`` refinement steps; with ``icp_iterations > 0`` one more
    stage follows: :func:`ctxpose_jax.lib3d.icp.icp_each` of the batch's model points onto
    its cloud, started from stage ``icp_from``; with ``verification`` the last stage is the
    best of its hypotheses, each refined ``icp_from`` times and then fitted by
    ``icp_iterations`` of ICP, by their fit to the depth
    (:func:`ctxpose_jax.pose.verification.verified_poses`; needs ``batch.depth_window``), and
    ``score`` ``(B,)`` its fit score.
    """
    poses = model.estimate_pose(params, PoseBatch.from_batch(batch), iterations)
    R, t = poses.rotations, poses.translations
    mp = batch.model_points
    if icp_iterations > 0:
        if not 0 <= icp_from <= iterations:
            raise ValueError(f"icp_from must be a refinement count in 0..{iterations}, got {icp_from}")
        fitted = icp.icp_each(R[icp_from], t[icp_from], batch.points, mp, icp_iterations)
        R = jnp.concatenate([R, fitted.rotation[None]])
        t = jnp.concatenate([t, fitted.translation[None]])
    extra = {}
    if verification is not None:
        if batch.depth_window is None:
            raise ValueError("verification needs the batch's depth windows (PipelineConfig.fit_window)")
        verified = verification_lib.verified_poses(
            model, params, PoseBatch.from_batch(batch), batch.depth_window, mp, verification, min(icp_from,
            iterations), icp_iterations,
        )  # fmt: skip
        R = jnp.concatenate([R, verified.rotations[-1][None]])
        t = jnp.concatenate([t, verified.translations[-1][None]])
        extra["score"] = verified.score

    def errors(R_i, t_i):
        add = jax.vmap(metrics.add)(R_i, t_i, batch.R_gt, batch.t_gt, mp)
        adds = jax.vmap(metrics.adds)(R_i, t_i, batch.R_gt, batch.t_gt, mp)
        nearest = jax.vmap(losses.nearest_point_distance)(R_i, t_i, mp, batch.target)
        train = jnp.where(batch.symmetric, nearest, losses.add_distance(R_i, t_i, mp, batch.target))
        return add, adds, train, metrics.rotation_error(R_i, batch.R_gt), metrics.translation_error(t_i, batch.t_gt)

    add, adds, train, re, te = jax.lax.map(lambda p: errors(*p), (R, t))
    return {
        "add": add,
        "adds": adds,
        "train_distance": train,
        "rotation_error": re,
        "translation_error": te,
        "R": R,
        "t": t,
        **extra,
    }
