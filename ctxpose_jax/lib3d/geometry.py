"""Rigid-body geometry: quaternions, poses, camera projection, nearest neighbours.

Conventions used throughout ctxpose-jax:

* A pose ``(R, t)`` maps model coordinates to camera coordinates,
  ``x_cam = R @ x_model + t``; ``R`` has shape ``(..., 3, 3)`` and ``t`` shape
  ``(..., 3)``.
* Quaternions are ``(w, x, y, z)``, scalar first.
* Cameras are OpenCV pinhole cameras ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``;
  pixel ``(col, row)`` is the image point ``(u, v) = (col, row)`` (integer pixel
  centres, as OpenCV and DenseFusion's back-projection use).
* Lengths are in metres inside the library; every function here is unit-agnostic.

Every function is pure, works under ``jax.jit``, ``jax.vmap`` and ``jax.grad``, and
broadcasts over leading batch dimensions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RotationParameterisation",
    "ROTATION",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "axis_angle_to_matrix",
    "compose_poses",
    "invert_pose",
    "transform_points",
    "fit_rigid_transform",
    "backproject",
    "depth_to_points",
    "project_points",
    "nearest_neighbor_indices",
    "nearest_neighbor_distances",
    "safe_norm",
]

# Squared-norm floor used when normalising a quaternion: keeps the value and the
# gradient finite for an all-zero input (which then maps to the identity).
_QUATERNION_NORM_FLOOR = 1e-12


def _check_last_dim(name: str, x: jax.Array, size: int) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {x.shape}")


def _check_rotation(name: str, R: jax.Array) -> None:
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {R.shape}")


def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """Rotation matrices of quaternions ``(w, x, y, z)``.

    The input need not be normalised: it is divided by its norm first (DenseFusion
    does the same with its network outputs). The norm is floored so that a
    near-zero quaternion gives a finite value and finite gradients; the exact zero
    quaternion maps to the identity.

    Args:
      q: ``(..., 4)`` quaternions, scalar first.

    Returns:
      ``(..., 3, 3)`` rotation matrices.
    """
    q = jnp.asarray(q)
    _check_last_dim("q", q, 4)
    sq = jnp.sum(q * q, axis=-1, keepdims=True)
    q = q * jax.lax.rsqrt(jnp.maximum(sq, _QUATERNION_NORM_FLOOR))
    # An exact zero quaternion normalises to zero; add the identity's w so it maps
    # to the identity rotation instead of the zero matrix.
    w = q[..., 0] + jnp.where(sq[..., 0] > 0, 0.0, 1.0).astype(q.dtype)
    x, y, z = q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (w * y + x * z)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


class RotationParameterisation(NamedTuple):
    """How the networks output a rotation: every head, refiner and loss asks this
    (one place to change the representation)."""

    size: int  #: numbers per rotation
    to_matrix: Callable[[jax.Array], jax.Array]  #: ``(..., size)`` -> ``(..., 3, 3)``
    identity: tuple[float, ...]  #: the parameters of the identity rotation (a refiner's start)


def matrix_to_quaternion(R: jax.Array) -> jax.Array:
    """Unit quaternions ``(w, x, y, z)`` of rotation matrices, with ``w >= 0``.

    Uses Shepperd's method (the branch with the largest diagonal term), which is
    accurate for every rotation, including half turns.

    Args:
      R: ``(..., 3, 3)`` rotation matrices.

    Returns:
      ``(..., 4)`` unit quaternions with a non-negative scalar part.
    """
    R = jnp.asarray(R)
    _check_rotation("R", R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate (unnormalised) quaternions; each is accurate when its leading
    # term is the largest, i.e. far from zero.
    cand = jnp.stack(
        [
            jnp.stack([1 + trace, m21 - m12, m02 - m20, m10 - m01], -1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    best = jnp.argmax(jnp.stack([trace, m00, m11, m22], -1), axis=-1)
    q = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q * jax.lax.rsqrt(jnp.maximum(jnp.sum(q * q, -1, keepdims=True), _QUATERNION_NORM_FLOOR))
    return jnp.where(q[..., :1] < 0, -q, q)


#: The networks' rotation output: unnormalised quaternions ``(w, x, y, z)``, as DenseFusion's.
ROTATION = RotationParameterisation(size=4, to_matrix=quaternion_to_matrix, identity=(1.0, 0.0, 0.0, 0.0))


def axis_angle_to_matrix(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotation by ``angle`` radians about ``axis`` (Rodrigues' formula).

    Args:
      axis: ``(..., 3)`` rotation axes (normalised here).
      angle: ``(...)`` angles in radians, broadcast against ``axis[..., 0]``.

    Returns:
      ``(..., 3, 3)`` rotation matrices.
    """
    axis = jnp.asarray(axis)
    _check_last_dim("axis", axis, 3)
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    angle = jnp.asarray(angle, dtype=axis.dtype)
    batch = jnp.broadcast_shapes(axis.shape[:-1], angle.shape)
    axis, angle = jnp.broadcast_to(axis, (*batch, 3)), jnp.broadcast_to(angle, batch)
    half = 0.5 * angle
    q = jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)
    return quaternion_to_matrix(q)


def compose_poses(R1: jax.Array, t1: jax.Array, R2: jax.Array, t2: jax.Array):
    """The pose ``T1 @ T2``: first apply ``(R2, t2)``, then ``(R1, t1)``.

    Returns:
      ``(R1 @ R2, R1 @ t2 + t1)``.
    """
    _check_rotation("R1", R1)
    _check_rotation("R2", R2)
    return R1 @ R2, jnp.einsum("...ij,...j->...i", R1, t2) + t1


def invert_pose(R: jax.Array, t: jax.Array):
    """The inverse pose ``(R^T, -R^T t)``."""
    _check_rotation("R", R)
    Rt = jnp.swapaxes(R, -1, -2)
    return Rt, -jnp.einsum("...ij,...j->...i", Rt, t)


def transform_points(R: jax.Array, t: jax.Array, points: jax.Array) -> jax.Array:
    """Points ``(..., N, 3)`` under the pose: ``points @ R^T + t``.

    ``R`` is ``(..., 3, 3)`` and ``t`` is ``(..., 3)``; the leading dimensions of
    all three broadcast.
    """
    _check_rotation("R", R)
    _check_last_dim("t", t, 3)
    _check_last_dim("points", points, 3)
    return points @ jnp.swapaxes(R, -1, -2) + t[..., None, :]


def fit_rigid_transform(source: jax.Array, target: jax.Array, weights: jax.Array | None = None):
    """The rigid pose that best maps ``source`` onto ``target`` (weighted Kabsch).

    Minimises ``sum_i w_i || R source_i + t - target_i ||^2`` in closed form (the
    SVD of the weighted cross-covariance, with the reflection removed). With
    ``source`` in model coordinates and ``target`` the observed cloud in camera
    coordinates, ``(R, t)`` maps model to camera (``x_cam = R x_model + t``).

    Args:
      source, target: ``(..., N, 3)`` corresponding points.
      weights: ``(..., N)`` non-negative weights (all ones if None); their scale
        does not matter. All-zero weights give equal weights.

    Returns:
      ``(R (..., 3, 3), t (..., 3))``.

    Differentiable, except where the cross-covariance has repeated singular values
    (e.g. fewer than three non-collinear points), where the SVD's gradient is not
    finite: callers that train through it should guard against that case.
    """
    _check_last_dim("source", source, 3)
    _check_last_dim("target", target, 3)
    if source.shape[-2] != target.shape[-2]:
        raise ValueError(
            f"source and target must have the same number of points, got {source.shape} and {target.shape}"
        )
    if weights is None:
        weights = jnp.ones(jnp.broadcast_shapes(source.shape[:-1], target.shape[:-1]), source.dtype)
    if weights.shape[-1] != source.shape[-2]:
        raise ValueError(f"weights must be (..., {source.shape[-2]}), got {weights.shape}")
    total = jnp.sum(weights, axis=-1, keepdims=True)
    w = jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), 1.0 / weights.shape[-1])
    mu_s = jnp.einsum("...n,...nk->...k", w, source)
    mu_t = jnp.einsum("...n,...nk->...k", w, target)
    H = jnp.einsum("...n,...ni,...nj->...ij", w, source - mu_s[..., None, :], target - mu_t[..., None, :])
    U, _, Vt = jnp.linalg.svd(H)
    V, Ut = jnp.swapaxes(Vt, -1, -2), jnp.swapaxes(U, -1, -2)
    d = jnp.sign(jnp.linalg.det(V @ Ut))
    d = jnp.where(d == 0, 1.0, d)
    flip = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d], -1)
    R = (V * flip[..., None, :]) @ Ut
    return R, mu_t - jnp.einsum("...ij,...j->...i", R, mu_s)


def _intrinsics(K: jax.Array):
    K = jnp.asarray(K)
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {K.shape}")
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def backproject(depth: jax.Array, rows: jax.Array, cols: jax.Array, K: jax.Array) -> jax.Array:
    """Camera-frame 3D points of pixels with known depth (DenseFusion's convention).

    ``x = (col - cx) z / fx``, ``y = (row - cy) z / fy``, ``z = depth``, with integer
    pixel centres. Depth in metres gives points in metres.

    Args:
      depth: ``(..., N)`` depth values (z, not ray length).
      rows, cols: ``(..., N)`` pixel row and column indices in the full image.
      K: ``(..., 3, 3)`` intrinsics, broadcast against the leading dimensions.

    Returns:
      ``(..., N, 3)`` points in the camera frame.
    """
    fx, fy, cx, cy = _intrinsics(K)
    z = jnp.asarray(depth)
    x = (jnp.asarray(cols, z.dtype) - cx[..., None]) * z / fx[..., None]
    y = (jnp.asarray(rows, z.dtype) - cy[..., None]) * z / fy[..., None]
    return jnp.stack([x, y, z], axis=-1)


def depth_to_points(depth: jax.Array, K: jax.Array, origin=(0, 0)) -> jax.Array:
    """Back-projects every pixel of a depth image or crop.

    Args:
      depth: ``(..., H, W)`` depth (metres in, metres out); zero means no
        measurement and gives the point ``(0, 0, 0)``.
      K: ``(3, 3)`` intrinsics of the full image.
      origin: ``(row, col)`` of the crop's top-left pixel in the full image.

    Returns:
      ``(..., H, W, 3)`` camera-frame points.
    """
    depth = jnp.asarray(depth)
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {depth.shape}")
    h, w = depth.shape[-2:]
    rows, cols = jnp.meshgrid(jnp.arange(h) + origin[0], jnp.arange(w) + origin[1], indexing="ij")
    flat = depth.reshape(depth.shape[:-2] + (h * w,))
    pts = backproject(flat, rows.reshape(-1), cols.reshape(-1), K)
    return pts.reshape(depth.shape + (3,))


def project_points(points: jax.Array, K: jax.Array) -> jax.Array:
    """Pixel coordinates ``(u, v)`` of camera-frame points: ``u = fx x / z + cx``.

    Args:
      points: ``(..., N, 3)`` camera-frame points with ``z > 0``.
      K: ``(..., 3, 3)`` intrinsics, broadcast against the leading dimensions.

    Returns:
      ``(..., N, 2)`` image points (column, row).
    """
    _check_last_dim("points", points, 3)
    fx, fy, cx, cy = _intrinsics(K)
    z = points[..., 2]
    u = fx[..., None] * points[..., 0] / z + cx[..., None]
    v = fy[..., None] * points[..., 1] / z + cy[..., None]
    return jnp.stack([u, v], axis=-1)


# Largest index width packed into the low mantissa bits of a squared distance.
# Beyond it the packing would cost too much precision and a plain argmin is used.
_MAX_PACKED_INDEX_BITS = 12
# Pairs per step of the sequential loop over batch elements: big enough to
# amortise the loop, small enough to stay in cache (about 4 MB of float32).
_PAIRS_PER_STEP = 1 << 20


def _sortable_int(d2: jax.Array) -> jax.Array:
    """Bit pattern of floats as signed integers with the same ordering."""
    int_type = jnp.int64 if d2.dtype == jnp.float64 else jnp.int32
    bits = jax.lax.bitcast_convert_type(d2, int_type)
    sign_free = jnp.array(jnp.iinfo(int_type).max, int_type)
    return bits ^ ((bits >> (jnp.iinfo(int_type).bits - 1)) & sign_free)


def _nearest_indices_one(query: jax.Array, ref: jax.Array) -> jax.Array:
    """Nearest ``ref`` index for each ``query`` point; query (Q,3), ref (R,3)."""
    centre = jnp.mean(ref, axis=0)
    query, ref = query - centre, ref - centre
    # (R, Q) squared distances as |r|^2 - 2 r.q + |q|^2, the three-term dot products written
    # out so that XLA fuses them into the reduction (a K = 3 matrix product runs slowly on its
    # CPU backend); reducing over the leading axis keeps it vectorised across queries.
    cross = ref[:, 0:1] * query[None, :, 0] + ref[:, 1:2] * query[None, :, 1] + ref[:, 2:3] * query[None, :, 2]
    d2 = jnp.sum(ref * ref, -1)[:, None] - 2.0 * cross + jnp.sum(query * query, -1)[None, :]
    n_ref = ref.shape[0]
    bits = max(1, (n_ref - 1).bit_length())
    if bits > _MAX_PACKED_INDEX_BITS:
        return jnp.argmin(d2, axis=0).astype(jnp.int32)
    # argmin is slow on CPU; instead the index goes into the low mantissa bits of
    # the distance and one integer min finds both. The few bits lost only matter
    # between near-ties, and callers recompute the distance of the chosen pair.
    keys = _sortable_int(d2)
    mask = jnp.array((1 << bits) - 1, keys.dtype)
    idx = jnp.arange(n_ref, dtype=keys.dtype)[:, None]
    return (jnp.min((keys & ~mask) | idx, axis=0) & mask).astype(jnp.int32)


def nearest_neighbor_indices(query: jax.Array, ref: jax.Array) -> jax.Array:
    """For each query point, the index of its nearest reference point.

    Exact up to near-ties (two candidates whose squared distances agree to about
    ``2**-11`` relative precision), where either may be returned. No gradient flows
    through the indices. Memory stays bounded for large batches: batch elements
    are processed in cache-sized groups.

    Args:
      query: ``(..., Q, 3)`` points.
      ref: ``(..., R, 3)`` points; leading dimensions broadcast with ``query``'s.

    Returns:
      ``(..., Q)`` int32 indices into ``ref``'s second-to-last axis.
    """
    _check_last_dim("query", query, 3)
    _check_last_dim("ref", ref, 3)
    return _nearest_indices(jax.lax.stop_gradient(jnp.asarray(query)), jax.lax.stop_gradient(jnp.asarray(ref)))


@jax.custom_jvp
@jax.custom_batching.custom_vmap
def _nearest_indices(query: jax.Array, ref: jax.Array) -> jax.Array:
    batch = jnp.broadcast_shapes(query.shape[:-2], ref.shape[:-2])
    n_q, n_r = query.shape[-2], ref.shape[-2]
    if math.prod(ref.shape[:-2]) == 1:
        # One reference set for every query (a target shared by all hypotheses):
        # search it for cache-sized chunks of all the queries at once.
        flat = jnp.broadcast_to(query, batch + (n_q, 3)).reshape((-1, 3))
        chunk = max(1, min(flat.shape[0], _PAIRS_PER_STEP // (4 * n_r)))
        pad = -flat.shape[0] % chunk
        flat = jnp.concatenate([flat, jnp.zeros((pad, 3), flat.dtype)])
        r = ref.reshape((n_r, 3))
        idx = jax.lax.map(lambda q: _nearest_indices_one(q, r), flat.reshape((-1, chunk, 3)))
        return idx.reshape(-1)[: flat.shape[0] - pad].reshape(batch + (n_q,))
    q = jnp.broadcast_to(query, batch + (n_q, 3)).reshape((-1, n_q, 3))
    r = jnp.broadcast_to(ref, batch + (n_r, 3)).reshape((-1, n_r, 3))
    group = max(1, min(q.shape[0], _PAIRS_PER_STEP // max(1, n_q * n_r)))
    idx = jax.lax.map(lambda qr: _nearest_indices_one(*qr), (q, r), batch_size=group)
    return idx.reshape(batch + (n_q,))


@_nearest_indices.def_vmap
def _nearest_indices_vmap(axis_size, in_batched, query, ref):
    # Under vmap the search sees the whole batch, so it keeps its cache-sized groups (vmap of
    # the one-set search would hold every element's distance matrix at once: 7x slower at
    # 64 x 128 x 2,000 points). The batch axis leads; an unbatched set broadcasts.
    ndim = max(x.ndim + (not batched) for x, batched in zip((query, ref), in_batched, strict=True))

    def lift(x, batched):  # the batch axis first, then singleton axes so that the rest broadcast
        if batched:
            return x.reshape(x.shape[:1] + (1,) * (ndim - x.ndim) + x.shape[1:])
        return x.reshape((1,) * (ndim - x.ndim) + x.shape)

    query, ref = lift(query, in_batched[0]), lift(ref, in_batched[1])
    query = jnp.broadcast_to(query, (axis_size, *query.shape[1:]))
    return _nearest_indices(query, ref), True


@_nearest_indices.defjvp
def _nearest_indices_jvp(primals, tangents):
    indices = _nearest_indices(*primals)
    return indices, np.zeros(indices.shape, jax.dtypes.float0)


def nearest_neighbor_distances(query: jax.Array, ref: jax.Array) -> jax.Array:
    """For each query point, the Euclidean distance to its nearest reference point.

    The neighbour is found without gradient (:func:`nearest_neighbor_indices`);
    the distance of the chosen pair is then computed directly, so the value is
    accurate and differentiable in both point sets, like DenseFusion's knn loss.

    Args:
      query: ``(..., Q, 3)`` points.
      ref: ``(..., R, 3)`` points; leading dimensions broadcast.

    Returns:
      ``(..., Q)`` distances.
    """
    idx = nearest_neighbor_indices(query, ref)
    batch = idx.shape[:-1]
    ref_b = jnp.broadcast_to(ref, batch + ref.shape[-2:])
    nearest = jnp.take_along_axis(ref_b, idx[..., None], axis=-2)
    return safe_norm(query - nearest)


def safe_norm(v: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis with a finite gradient at zero."""
    sq = jnp.sum(v * v, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)
