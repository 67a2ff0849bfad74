"""Pose-error metrics of the BOP toolkit and the LineMOD / YCB-Video protocols.

Signatures follow ``bop_toolkit_lib.pose_error``: estimated pose first, then the
ground truth, then the model points. Every metric broadcasts over leading batch
dimensions of the poses (``R`` ``(..., 3, 3)``, ``t`` ``(..., 3)``), so many
hypotheses or frames are scored in one call against one model ``pts`` ``(M, 3)``.
All metrics are unit-agnostic (BOP uses mm; ctxpose-jax uses metres) and pure
JAX, so they can be jitted and, where the metric is smooth, differentiated.

Poses map model to camera coordinates, ``x_cam = R x_model + t``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ctxpose_jax.lib3d import geometry

__all__ = [
    "add",
    "adds",
    "mssd",
    "mspd",
    "vsd",
    "VSD_TAUS",
    "VSD_DELTA",
    "rotation_error",
    "translation_error",
    "projection_error",
    "accuracy",
    "accuracy_below_diameter",
    "auc",
]


def _check_pose(R, t, name: str):
    R, t = jnp.asarray(R), jnp.asarray(t)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R_{name} must have shape (..., 3, 3), got {R.shape}")
    if t.ndim < 1 or t.shape[-1] != 3:
        raise ValueError(f"t_{name} must have shape (..., 3), got {t.shape}")
    return R, t


def _check_points(pts):
    pts = jnp.asarray(pts)
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(f"pts must have shape (M, 3), got {pts.shape}")
    return pts


def add(R_est, t_est, R_gt, t_gt, pts) -> jax.Array:
    """ADD: mean distance between the model points under the two poses.

    ``mean_m || (R_est p_m + t_est) - (R_gt p_m + t_gt) ||``.

    Returns:
      Errors of shape ``broadcast(R_est, R_gt)[:-2]``, in the units of ``t``/``pts``.
    """
    R_est, t_est = _check_pose(R_est, t_est, "est")
    R_gt, t_gt = _check_pose(R_gt, t_gt, "gt")
    pts = _check_points(pts)
    # The difference of the two transforms is itself affine: one matmul, no
    # cancellation between two large camera-frame coordinates.
    diff = geometry.transform_points(R_est - R_gt, t_est - t_gt, pts)
    return jnp.mean(geometry.safe_norm(diff), axis=-1)


def adds(R_est, t_est, R_gt, t_gt, pts) -> jax.Array:
    """ADD-S (BOP ``adi``): for each GT-posed point, the distance to the nearest
    estimated point, averaged over the points.

    Memory is bounded: the pairwise distances of one pose are formed a few poses at
    a time, never for the whole batch at once.

    Returns:
      Errors of shape ``broadcast(R_est, R_gt)[:-2]``.
    """
    R_est, t_est = _check_pose(R_est, t_est, "est")
    R_gt, t_gt = _check_pose(R_gt, t_gt, "gt")
    pts = _check_points(pts)
    # Both sets relative to the GT translation: distances are unchanged and the
    # coordinates stay at model scale.
    gt = geometry.transform_points(R_gt, jnp.zeros_like(t_gt), pts)
    est = geometry.transform_points(R_est, t_est - t_gt, pts)
    return jnp.mean(geometry.nearest_neighbor_distances(gt, est), axis=-1)


def _over_symmetries(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t, point_error):
    """min over symmetries of max over points of ``point_error(est, gt_sym)``."""
    R_est, t_est = _check_pose(R_est, t_est, "est")
    R_gt, t_gt = _check_pose(R_gt, t_gt, "gt")
    pts = _check_points(pts)
    sym_R, sym_t = jnp.asarray(sym_R), jnp.asarray(sym_t)
    if sym_R.ndim != 3 or sym_R.shape[1:] != (3, 3) or sym_t.shape != (sym_R.shape[0], 3):
        raise ValueError(f"sym_R must be (S, 3, 3) and sym_t (S, 3), got {sym_R.shape} and {sym_t.shape}")
    est = geometry.transform_points(R_est, t_est, pts)
    batch = jnp.broadcast_shapes(R_est.shape[:-2], R_gt.shape[:-2], t_est.shape[:-1], t_gt.shape[:-1])

    def step(best, sym):
        R_s, t_s = geometry.compose_poses(R_gt, t_gt, sym[0], sym[1])
        gt = geometry.transform_points(R_s, t_s, pts)
        # In the poses' precision, whatever K's (a float64 camera with float64 enabled).
        return jnp.minimum(best, jnp.max(point_error(est, gt), axis=-1).astype(best.dtype)), None

    init = jnp.full(batch, jnp.inf, dtype=est.dtype)
    # A scan keeps one symmetry's points in memory at a time (BOP's discretised
    # continuous symmetries number in the hundreds).
    best, _ = jax.lax.scan(step, init, (sym_R.astype(est.dtype), sym_t.astype(est.dtype)))
    return best


def mssd(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t) -> jax.Array:
    """MSSD: Maximum Symmetry-aware Surface Distance (BOP).

    ``min_s max_m || (R_est p + t_est) - (R_gt (S_R p + S_t) + t_gt) ||``.

    Args:
      sym_R, sym_t: ``(S, 3, 3)`` and ``(S, 3)`` symmetry transformations of the
        model, identity included (:func:`ctxpose_jax.lib3d.symmetry.symmetry_transformations`).
    """
    distance = lambda est, gt: geometry.safe_norm(est - gt)
    return _over_symmetries(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t, distance)


def mspd(R_est, t_est, R_gt, t_gt, K, pts, sym_R, sym_t) -> jax.Array:
    """MSPD: Maximum Symmetry-aware Projection Distance (BOP), in pixels.

    Args:
      K: ``(3, 3)`` intrinsics.
      sym_R, sym_t: symmetry transformations as for :func:`mssd`.
    """
    K = jnp.asarray(K)
    distance = lambda est, gt: geometry.safe_norm(geometry.project_points(est, K) - geometry.project_points(gt, K))
    return _over_symmetries(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t, distance)


#: BOP 2019+ misalignment tolerances of VSD, fractions of the object's diameter
VSD_TAUS = tuple(0.05 * k for k in range(1, 11))
#: BOP's VSD visibility tolerance for LM, LM-O and most datasets: 15 mm (in metres)
VSD_DELTA = 0.015


def _distance_image(depth, K):
    """Each pixel's distance from the camera centre (BOP ``depth_im_to_dist_im_fast``): pixel
    ``(col, row)`` is the image point ``(col, row)``."""
    rows, cols = jnp.meshgrid(jnp.arange(depth.shape[-2]), jnp.arange(depth.shape[-1]), indexing="ij")
    x = (cols - K[..., 0, 2, None, None]) * depth / K[..., 0, 0, None, None]
    y = (rows - K[..., 1, 2, None, None]) * depth / K[..., 1, 1, None, None]
    return jnp.sqrt(x**2 + y**2 + depth**2)


def vsd(depth_est, depth_gt, depth_test, K, diameter, delta: float = VSD_DELTA, taus=VSD_TAUS) -> jax.Array:
    """VSD: Visible Surface Discrepancy (BOP: ``bop_toolkit_lib.pose_error.vsd``, ``bop19``
    visibility, step cost, tolerances normalised by the diameter), one error per ``tau``.

    The two poses enter as the model's depth rendered at each (0 where the model is not); the
    visible part of each is where it is not more than ``delta`` behind the observed depth
    ``depth_test`` (or where nothing was measured), and the estimate's also where the ground
    truth's is visible and the estimate covers. On the union ``U`` of the two visible parts,
    ``e = (pixels of the intersection whose distances differ by tau diameters or more + pixels
    outside the intersection) / |U|``; 1 where ``U`` is empty. Distances are along the rays
    (depth turned into distance from the camera centre, as BOP does).

    Args:
      depth_est, depth_gt, depth_test: ``(..., H, W)`` depth images (metres; 0: none).
      K: ``(..., 3, 3)`` the camera; diameter: the object's (metres).
      delta: visibility tolerance (metres); taus: misalignment tolerances (fractions of the diameter).

    Returns:
      ``(..., len(taus))`` errors in [0, 1].
    """
    depth_est, depth_gt, depth_test, K = (jnp.asarray(x) for x in (depth_est, depth_gt, depth_test, K))
    if not depth_est.shape == depth_gt.shape == depth_test.shape or depth_est.ndim < 2:
        raise ValueError(f"depth images must be one (..., H, W), got {depth_est.shape}, {depth_gt.shape}, "
                         f"{depth_test.shape}")  # fmt: skip
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (..., 3, 3), got {K.shape}")
    dist_test, dist_gt, dist_est = (_distance_image(d, K) for d in (depth_test, depth_gt, depth_est))
    visible = lambda dist: ((dist - dist_test <= delta) | (dist_test == 0)) & (dist > 0)
    visib_gt = visible(dist_gt)
    visib_est = visible(dist_est) | (visib_gt & (dist_est > 0))
    inter, union = visib_gt & visib_est, visib_gt | visib_est
    union_count = jnp.sum(union, axis=(-2, -1))
    outside = union_count - jnp.sum(inter, axis=(-2, -1))
    dists = jnp.abs(dist_gt - dist_est) / jnp.asarray(diameter)[..., None, None]
    taus = jnp.asarray(taus, dists.dtype)
    far = jnp.sum(inter[..., None, :, :] & (dists[..., None, :, :] >= taus[:, None, None]), axis=(-2, -1))
    errors = (far + outside[..., None]) / jnp.maximum(union_count, 1)[..., None]
    return jnp.where(union_count[..., None] > 0, errors, 1.0)


def rotation_error(R_est, R_gt) -> jax.Array:
    """Angle of ``R_est R_gt^T`` in **degrees** (BOP ``re``).

    Below 90 degrees the angle is ``atan2(sin, cos)`` of the relative rotation,
    which keeps its digits in float32 where BOP's ``arccos`` of the trace loses them
    (1e-4 degrees in float32 turns into 100 % error otherwise); above, ``arccos`` as
    BOP, which is better conditioned there for slightly non-orthonormal inputs.
    """
    R_est, R_gt = jnp.asarray(R_est), jnp.asarray(R_gt)
    rel = R_est @ jnp.swapaxes(R_gt, -1, -2)
    cos = 0.5 * (jnp.trace(rel, axis1=-2, axis2=-1) - 1.0)
    skew = jnp.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * geometry.safe_norm(skew)
    small = jnp.arctan2(sin, cos)
    large = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
    return jnp.degrees(jnp.where(cos > 0, small, large))


def translation_error(t_est, t_gt) -> jax.Array:
    """``|| t_est - t_gt ||`` (BOP ``te``)."""
    return geometry.safe_norm(jnp.asarray(t_est) - jnp.asarray(t_gt))


def projection_error(R_est, t_est, R_gt, t_gt, K, pts) -> jax.Array:
    """Mean 2D distance between the projected model points, in pixels (BOP ``proj``)."""
    R_est, t_est = _check_pose(R_est, t_est, "est")
    R_gt, t_gt = _check_pose(R_gt, t_gt, "gt")
    pts = _check_points(pts)
    K = jnp.asarray(K)
    est = geometry.project_points(geometry.transform_points(R_est, t_est, pts), K)
    gt = geometry.project_points(geometry.transform_points(R_gt, t_gt, pts), K)
    return jnp.mean(geometry.safe_norm(est - gt), axis=-1)


def accuracy(errors, thresholds) -> jax.Array:
    """Fraction of ``errors`` strictly below ``thresholds`` (which broadcast)."""
    return jnp.mean(jnp.asarray(errors) < jnp.asarray(thresholds))


def accuracy_below_diameter(errors, diameters, k: float = 0.1) -> jax.Array:
    """The LineMOD criterion: fraction of ADD(-S) errors below ``k * diameter``."""
    return accuracy(errors, k * jnp.asarray(diameters))


def auc(errors, max_threshold: float = 0.1) -> jax.Array:
    """Area under the accuracy-threshold curve for thresholds in ``[0, max_threshold]``,
    normalised to ``[0, 1]`` (the YCB-Video ADD-S AUC with ``max_threshold`` 10 cm).

    Computed exactly for the empirical curve: ``mean(clip(1 - e / max_threshold, 0, 1))``
    (the YCB-Video toolbox approximates the same integral numerically).
    """
    e = jnp.asarray(errors)
    return jnp.mean(jnp.clip(1.0 - e / max_threshold, 0.0, 1.0))
