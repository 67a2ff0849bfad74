"""Geometric pose fitting of a known model to an observed point cloud.

Two ways to move a pose until the posed model explains the observed cloud:

* :func:`icp`, the classical closed-form ICP (Besl and McKay 1992): match each
  observed point to its nearest posed model point, solve the rigid fit of those
  pairs (weighted Kabsch), repeat. A network's pose refined this way is what
  DenseFusion reports as "+ ICP" on YCB-Video. :func:`icp_each` runs it on a batch.
* :func:`fit_pose_to_cloud`, a differentiable ICP: Adam on the mean distance from
  each observed point to the nearest posed model point. Useful as a check that
  the losses' gradients point the right way.

Both work on one object; ``vmap`` them over objects. Poses map model to camera,
``x_cam = R x_model + t``; metres.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from ctxpose_jax.lib3d import geometry

__all__ = ["FitResult", "cloud_to_model_distance", "fit_pose_to_cloud", "icp", "icp_each"]


class FitResult(NamedTuple):
    rotation: jax.Array  #: (..., 3, 3) fitted rotation
    translation: jax.Array  #: (..., 3) fitted translation
    losses: jax.Array  #: (..., steps) loss at every step


def cloud_to_model_distance(R, t, cloud, model_points) -> jax.Array:
    """Mean distance from each observed point to the nearest posed model point.

    Args:
      R, t: ``(3, 3)``, ``(3,)`` pose.
      cloud: ``(N, 3)`` observed camera-frame points.
      model_points: ``(M, 3)`` model-frame points.
    """
    posed = geometry.transform_points(R, t, model_points)
    return jnp.mean(geometry.nearest_neighbor_distances(cloud, posed))


def fit_pose_to_cloud(R0, t0, cloud, model_points, steps: int = 150, learning_rate: float = 3e-3) -> FitResult:
    """Refines the pose ``(R0, t0)`` so that the posed model explains ``cloud``.

    The update is a left-multiplied rotation ``R = R(q) R0`` (``q`` starts at the
    identity quaternion) and ``t = t0 + dt``, optimised with Adam for ``steps``
    steps inside one ``lax.scan``. Jit it (``steps`` static) and ``vmap`` it over
    many objects as needed.

    Args:
      R0, t0: ``(3, 3)``, ``(3,)`` initial pose.
      cloud: ``(N, 3)`` observed points (metres).
      model_points: ``(M, 3)`` model points (metres).
      steps: number of Adam steps.
      learning_rate: Adam's step size, in metres (and radians) per step.
    """
    centre = jnp.mean(cloud, axis=0)
    params = (jnp.array([1.0, 0.0, 0.0, 0.0], cloud.dtype), jnp.zeros(3, cloud.dtype))

    def pose(params):
        q, dt = params
        dR = geometry.quaternion_to_matrix(q)
        # Rotate about the cloud centre so rotation and translation decouple.
        return dR @ R0, dR @ (t0 - centre) + centre + dt

    def loss_fn(params):
        R, t = pose(params)
        return cloud_to_model_distance(R, t, cloud, model_points)

    optimiser = optax.adam(learning_rate)

    def step(carry, _):
        params, state = carry
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, state = optimiser.update(grads, state, params)
        return (optax.apply_updates(params, updates), state), loss

    (params, _), history = jax.lax.scan(step, (params, optimiser.init(params)), None, length=steps)
    R, t = pose(params)
    return FitResult(rotation=R, translation=t, losses=history)


def icp(R0, t0, cloud, model_points, iterations: int = 30, inlier_distance: float | None = None) -> FitResult:
    """Point-to-point ICP of ``model_points`` posed at ``(R0, t0)`` onto ``cloud``.

    Each iteration pairs every observed point with its nearest posed model point
    and replaces the pose by the rigid fit of the pairs
    (:func:`ctxpose_jax.lib3d.geometry.fit_rigid_transform`, in model coordinates, so
    the result is a pose, not a correction). Observed points, not model points,
    are matched: the cloud sees one side of the object, and every observed point
    has a model point, not the other way round. Runs in one ``lax.while_loop``; jit it
    (``iterations`` static) and ``vmap`` it over objects. No gradient is meant to
    flow through it (the matching is discrete).

    Args:
      R0, t0: ``(3, 3)``, ``(3,)`` initial pose (e.g. the network's).
      cloud: ``(N, 3)`` observed camera-frame points (metres).
      model_points: ``(M, 3)`` model-frame points; denser sets converge closer.
      iterations: ICP iterations.
      inlier_distance: pairs farther apart than this (metres) are left out of the
        fit (None: all pairs; on the demo's held-out scenes trimming lost accuracy).

    The loop ends early, with the same result, once an iteration pairs the points as the
    one before it (and keeps the same inliers): the fit would return the pose it started
    from at every further iteration.

    Returns:
      :class:`FitResult` with ``losses`` the mean pair distance before each iteration.
    """
    for name, x, shape in (("R0", R0, (3, 3)), ("t0", t0, (3,))):
        if x.shape != shape:
            raise ValueError(f"{name} must be {shape} (vmap icp over objects), got {x.shape}")
    for name, x in (("cloud", cloud), ("model_points", model_points)):
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"{name} must be (points, 3) (vmap icp over objects), got {x.shape}")

    def step(state):
        k, R, t, previous, was_inlier, losses = state
        posed = geometry.transform_points(R, t, model_points)
        nearest = geometry.nearest_neighbor_indices(cloud, posed)
        distance = geometry.safe_norm(posed[nearest] - cloud)
        inlier = jnp.ones(distance.shape, bool) if inlier_distance is None else distance < inlier_distance
        losses = jnp.where(jnp.arange(iterations) >= k, jnp.mean(distance), losses)
        R, t = geometry.fit_rigid_transform(model_points[nearest], cloud, inlier.astype(cloud.dtype))
        changed = jnp.any(nearest != previous) | jnp.any(inlier != was_inlier)
        return k + 1, R, t, nearest, inlier, losses, changed

    # Pairs (and inliers) equal to the last iteration's give the same fit, the pose it came
    # from: a fixed point, so the loop stops there with exactly the pose (and losses) that
    # the remaining iterations would return.
    pairs = jnp.full(cloud.shape[0], -1, jnp.int32)  # no index: the first iteration always changes them
    start = (0, R0, t0, pairs, jnp.ones(cloud.shape[0], bool), jnp.zeros(iterations, cloud.dtype), True)
    _, R, t, _, _, history, _ = jax.lax.while_loop(
        lambda state: (state[0] < iterations) & state[-1], lambda state: step(state[:-1]), start
    )
    return FitResult(rotation=R, translation=t, losses=history)


def icp_each(R0, t0, cloud, model_points, iterations: int = 30, inlier_distance: float | None = None) -> FitResult:
    """:func:`icp` of each element of a batch, one after another in one computation.

    ``vmap`` of :func:`icp` runs its loop for every element until the slowest one reaches its
    fixed point; here (``lax.map``) each element stops at its own, with the same result. The
    nearest-neighbour search inside takes one element at a time either way, so nothing is lost
    to the sequence. Jit it (``iterations`` static).

    Args:
      R0, t0: ``(B, 3, 3)``, ``(B, 3)`` initial poses.
      cloud: ``(B, N, 3)`` observed points of each element.
      model_points: ``(B, M, 3)`` model points of each element.
      iterations, inlier_distance: as :func:`icp`'s.

    Returns:
      :class:`FitResult` of ``(B, ...)`` arrays.
    """
    for name, x, tail in (("R0", R0, (3, 3)), ("t0", t0, (3,))):
        if x.ndim != len(tail) + 1 or x.shape[1:] != tail:
            raise ValueError(f"{name} must be (B, {', '.join(map(str, tail))}), got {x.shape}")
    for name, x in (("cloud", cloud), ("model_points", model_points)):
        if x.ndim != 3 or x.shape[-1] != 3 or x.shape[0] != R0.shape[0]:
            raise ValueError(f"{name} must be (B={R0.shape[0]}, points, 3), got {x.shape}")
    return jax.lax.map(lambda a: icp(*a, iterations=iterations, inlier_distance=inlier_distance),
                       (R0, t0, cloud, model_points))  # fmt: skip
