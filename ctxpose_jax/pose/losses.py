"""Training losses of the estimator and the refiner (DenseFusion's, plus a
symmetry-aware ADD).

Notation: a sample has ``N`` observed points ``points`` ``(N, 3)`` (camera frame,
metres), ``M`` model points ``model_points`` ``(M, 3)`` (model frame) and the
``target`` ``(M, 3)``: the model points under the ground-truth pose. The estimator
predicts, per observed point ``i``, a quaternion ``pred_r[i]`` ``(w, x, y, z)``
(unnormalised), a translation offset ``pred_t[i]`` and a confidence
``pred_c[i]`` in ``(0, 1)``; hypothesis ``i`` is the pose
``(R(pred_r[i]), points[i] + pred_t[i])``, mapping model to camera coordinates.

The distance functions take poses ``R`` ``(..., 3, 3)``, ``t`` ``(..., 3)`` and point
sets ``(..., M, 3)`` whose leading dimensions broadcast, so hypotheses and batches
are vectorised by adding axes. The per-sample losses (:func:`estimator_loss`,
:func:`refiner_loss`) take one sample; batch them with ``jax.vmap`` (which
evaluates both distances of a symmetric/non-symmetric mix) or ``jax.lax.map``
(which evaluates only the distance each sample needs).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ctxpose_jax.lib3d import geometry

__all__ = [
    "hypothesis_poses",
    "add_distance",
    "nearest_point_distance",
    "symmetric_targets",
    "symmetry_aware_add_distance",
    "confidence_weighted_objective",
    "model_coordinates",
    "coordinate_loss",
    "to_pose_frame",
    "EstimatorLoss",
    "estimator_loss",
    "RefinerLoss",
    "refiner_loss",
]

# Confidences are floored before the log so that c -> 0 gives a large but finite
# loss and gradient rather than inf / NaN.
_CONFIDENCE_FLOOR = 1e-12


def hypothesis_poses(pred_r: jax.Array, pred_t: jax.Array, points: jax.Array):
    """Per-point pose hypotheses of the estimator.

    Args:
      pred_r: ``(..., N, 4)`` quaternions ``(w, x, y, z)``, not necessarily unit.
      pred_t: ``(..., N, 3)`` translation offsets.
      points: ``(..., N, 3)`` observed cloud; hypothesis ``i``'s translation is
        ``points[i] + pred_t[i]``.

    Returns:
      ``(R (..., N, 3, 3), t (..., N, 3))``.
    """
    if (
        pred_t.shape != points.shape
        or pred_r.shape[:-1] != points.shape[:-1]
        or pred_r.shape[-1] != geometry.ROTATION.size
    ):
        raise ValueError(
            f"pred_r, pred_t and points must be (..., N, {geometry.ROTATION.size}), (..., N, 3), (..., N, 3); got "
            f"{pred_r.shape}, {pred_t.shape}, {points.shape}"
        )
    return geometry.ROTATION.to_matrix(pred_r), points + pred_t


def add_distance(R, t, model_points, target) -> jax.Array:
    """ADD: ``mean_m || R p_m + t - target_m ||`` (non-symmetric objects).

    Args:
      R, t: ``(..., 3, 3)``, ``(..., 3)`` poses.
      model_points, target: ``(..., M, 3)``; leading dimensions broadcast with the
        poses'.

    Returns:
      ``(...)`` distances.
    """
    pred = geometry.transform_points(R, t, model_points)
    return jnp.mean(geometry.safe_norm(pred - target), axis=-1)


def nearest_point_distance(R, t, model_points, target) -> jax.Array:
    """DenseFusion's ADD-S training distance: for each *predicted* point, the
    distance to the nearest target point, averaged.

    The neighbour search carries no gradient (as in the reference's knn); the
    distances of the chosen pairs do. Note the direction is the opposite of the
    BOP metric :func:`ctxpose_jax.evaluation.metrics.adds`.

    Shapes as :func:`add_distance`.
    """
    pred = geometry.transform_points(R, t, model_points)
    return jnp.mean(geometry.nearest_neighbor_distances(pred, target), axis=-1)


def symmetric_targets(R_gt, t_gt, model_points, sym_R, sym_t) -> jax.Array:
    """The target under every symmetry of the object: ``R_gt (S_R p + S_t) + t_gt``.

    Args:
      R_gt, t_gt: ``(..., 3, 3)``, ``(..., 3)`` ground-truth poses.
      model_points: ``(..., M, 3)``.
      sym_R, sym_t: ``(..., S, 3, 3)``, ``(..., S, 3)`` symmetry transformations,
        identity first (:func:`ctxpose_jax.lib3d.symmetry.symmetry_transformations`; pad
        with identities to batch objects with different ``S``).

    Returns:
      ``(..., S, M, 3)`` targets.
    """
    R_s, t_s = geometry.compose_poses(R_gt[..., None, :, :], t_gt[..., None, :], sym_R, sym_t)
    return geometry.transform_points(R_s, t_s, model_points[..., None, :, :])


def symmetry_aware_add_distance(R, t, model_points, sym_targets) -> jax.Array:
    """ADD minimised over the object's symmetries: ``min_s ADD(pred, target_s)``.

    Exact for objects with known symmetries, where the nearest-point distance is
    only a proxy (it also rewards poses that no symmetry explains), and O(S M)
    instead of O(M^2). Symmetries are scanned one at a time without gradient to
    find the best one (the first of equally good ones), so memory does not grow
    with ``S``; the gradient is that of the chosen symmetry's ADD.

    Args:
      R, t, model_points: as :func:`add_distance`.
      sym_targets: ``(..., S, M, 3)`` from :func:`symmetric_targets`.

    Returns:
      ``(...)`` distances.
    """
    pred = geometry.transform_points(R, t, model_points)
    batch = jnp.broadcast_shapes(pred.shape[:-2], sym_targets.shape[:-3])
    no_grad_pred = jax.lax.stop_gradient(pred)

    def step(carry, target):
        best, best_s, s = carry
        d = jnp.mean(geometry.safe_norm(no_grad_pred - target), axis=-1)
        better = d < best
        return (jnp.where(better, d, best), jnp.where(better, s, best_s), s + 1), None

    init = (jnp.full(batch, jnp.inf, pred.dtype), jnp.zeros(batch, jnp.int32), jnp.int32(0))
    by_symmetry = jax.lax.stop_gradient(jnp.moveaxis(sym_targets, -3, 0))
    (_, best_s, _), _ = jax.lax.scan(step, init, by_symmetry)
    # The minimum's gradient is that of the chosen symmetry's ADD: recompute it
    # for that symmetry only, so the backward pass stores nothing per symmetry.
    targets = jnp.broadcast_to(sym_targets, batch + sym_targets.shape[-3:])
    chosen = jnp.take_along_axis(targets, best_s[..., None, None, None], axis=-3)[..., 0, :, :]
    return jnp.mean(geometry.safe_norm(pred - chosen), axis=-1)


def confidence_weighted_objective(distances, confidence, w) -> jax.Array:
    """DenseFusion's objective ``mean_i(d_i c_i - w log c_i)`` over the last axis.

    Args:
      distances: ``(..., N)`` per-hypothesis distances.
      confidence: ``(..., N)`` confidences in ``(0, 1]``.
      w: weight of the confidence regulariser (0.015 in the reference, 0.0045
        after its decay).

    Returns:
      ``(...)`` objectives.
    """
    c = jnp.clip(confidence, _CONFIDENCE_FLOOR, 1.0)
    return jnp.mean(distances * confidence - w * jnp.log(c), axis=-1)


def model_coordinates(R_gt, t_gt, points, sym_R=None, sym_t=None) -> jax.Array:
    """The model-frame coordinates of observed points under the ground truth,
    ``R_gt^T (p - t_gt)``, and under every equivalent pose of a symmetric object.

    Args:
      R_gt, t_gt: ``(..., 3, 3)``, ``(..., 3)`` ground-truth poses.
      points: ``(..., N, 3)`` observed cloud (camera frame).
      sym_R, sym_t: optional ``(..., S, 3, 3)``, ``(..., S, 3)`` symmetry
        transformations (identity first). The pose ``(R S_R, R S_t + t)`` is
        equivalent to ``(R, t)``, under it a point's coordinates are
        ``S_R^T (x - S_t)``.

    Returns:
      ``(..., N, 3)``, or ``(..., S, N, 3)`` with symmetries.
    """
    x = (points - t_gt[..., None, :]) @ R_gt
    if sym_R is None:
        return x
    return (x[..., None, :, :] - sym_t[..., :, None, :]) @ sym_R


def coordinate_loss(pred_x, points, R_gt, t_gt, sym_R=None, sym_t=None) -> jax.Array:
    """Dense coordinate loss: mean distance between each point's predicted and true
    model-frame coordinates (metres), the minimum over the object's symmetries
    when they are given (:func:`model_coordinates`).

    Args:
      pred_x: ``(..., N, 3)`` predicted coordinates; the other arguments as
        :func:`model_coordinates`.

    Returns:
      ``(...)`` losses.
    """
    if pred_x.shape[-2:] != points.shape[-2:]:
        raise ValueError(f"pred_x {pred_x.shape} and points {points.shape} must both be (..., N, 3)")
    target = model_coordinates(R_gt, t_gt, points, sym_R, sym_t)
    if sym_R is None:
        return jnp.mean(geometry.safe_norm(pred_x - target), axis=-1)
    per_symmetry = jnp.mean(geometry.safe_norm(pred_x[..., None, :, :] - target), axis=-1)
    return jnp.min(per_symmetry, axis=-1)


def to_pose_frame(R, t, points) -> jax.Array:
    """Points ``(..., N, 3)`` expressed in the frame of pose ``(R, t)``:
    ``(points - t) @ R``, i.e. ``R^T (p - t)``. No gradient flows (the refiner's
    inputs are detached in the reference)."""
    R, t, points = (jax.lax.stop_gradient(x) for x in (R, t, points))
    return (points - t[..., None, :]) @ R


class EstimatorLoss(NamedTuple):
    """Outputs of :func:`estimator_loss` for one sample."""

    loss: jax.Array  #: the confidence-weighted objective (scalar)
    distance: jax.Array  #: distance of the most confident hypothesis (scalar)
    rotation: jax.Array  #: (3, 3) most confident hypothesis' rotation
    translation: jax.Array  #: (3,) its translation
    new_points: jax.Array  #: (N, 3) cloud in that pose's frame (refiner input)
    new_target: jax.Array  #: (M, 3) target in that pose's frame


def _distance(R, t, model_points, target, symmetric, sym_targets):
    add_fn = lambda: add_distance(R, t, model_points, target)
    if sym_targets is not None:
        sym_fn = lambda: symmetry_aware_add_distance(R, t, model_points, sym_targets)
    else:
        sym_fn = lambda: nearest_point_distance(R, t, model_points, target)
    if isinstance(symmetric, bool):
        return sym_fn() if symmetric else add_fn()
    return jax.lax.cond(symmetric, sym_fn, add_fn)


def estimator_loss(
    pred_r,
    pred_t,
    pred_c,
    points,
    model_points,
    target,
    w,
    symmetric,
    sym_targets: jax.Array | None = None,
) -> EstimatorLoss:
    """The estimator's loss for one sample, as DenseFusion's ``Loss`` computes it.

    Hypothesis distances are ADD for non-symmetric objects and, for symmetric
    ones, the nearest-point distance or, when ``sym_targets`` is given, the
    symmetry-aware ADD. They enter :func:`confidence_weighted_objective`; the most
    confident hypothesis gives the reported distance and the refiner's inputs.

    Args:
      pred_r: ``(N, 4)`` quaternions; pred_t: ``(N, 3)`` offsets; pred_c: ``(N,)``
        confidences; points: ``(N, 3)`` cloud (camera frame, metres);
        model_points, target: ``(M, 3)``.
      w: confidence regulariser weight.
      symmetric: Python bool (chooses the distance when tracing) or a boolean
        scalar array (chosen at run time with ``lax.cond``).
      sym_targets: optional ``(S, M, 3)`` from :func:`symmetric_targets`.
    """
    if pred_c.shape != pred_r.shape[:-1]:
        raise ValueError(f"pred_c must have shape {pred_r.shape[:-1]}, got {pred_c.shape}")
    R, t = hypothesis_poses(pred_r, pred_t, points)
    mp, tg = model_points[None], target[None]
    st = None if sym_targets is None else sym_targets[None]
    distances = _distance(R, t, mp, tg, symmetric, st)
    loss = confidence_weighted_objective(distances, pred_c, w)
    best = jnp.argmax(pred_c)
    R_best, t_best = R[best], t[best]
    return EstimatorLoss(
        loss=loss,
        distance=distances[best],
        rotation=jax.lax.stop_gradient(R_best),
        translation=jax.lax.stop_gradient(t_best),
        new_points=to_pose_frame(R_best, t_best, points),
        new_target=to_pose_frame(R_best, t_best, target),
    )


class RefinerLoss(NamedTuple):
    """Outputs of :func:`refiner_loss` for one sample."""

    distance: jax.Array  #: the loss: distance of the refined pose (scalar)
    new_points: jax.Array  #: (N, 3) cloud in the predicted residual pose's frame
    new_target: jax.Array  #: (M, 3) target in that frame


def refiner_loss(
    pred_r,
    pred_t,
    points,
    model_points,
    target,
    symmetric,
    sym_targets: jax.Array | None = None,
) -> RefinerLoss:
    """The refiner's loss for one sample, as DenseFusion's ``Loss_refine``.

    ``points`` and ``target`` are in the frame of the current estimate; the refiner
    predicts a residual pose ``(R(pred_r), pred_t)`` (a global translation, not a
    per-point offset). The distance is ADD, or for symmetric objects the
    nearest-point distance (or the symmetry-aware ADD with ``sym_targets``
    expressed in the same frame). The returned cloud and target, in the residual
    pose's frame, are the next iteration's inputs.

    Args:
      pred_r: ``(4,)``; pred_t: ``(3,)``; points: ``(N, 3)``; model_points, target:
        ``(M, 3)``; symmetric, sym_targets: as :func:`estimator_loss`.
    """
    R = geometry.ROTATION.to_matrix(pred_r)
    distance = _distance(R, pred_t, model_points, target, symmetric, sym_targets)
    return RefinerLoss(
        distance=distance,
        new_points=to_pose_frame(R, pred_t, points),
        new_target=to_pose_frame(R, pred_t, target),
    )
