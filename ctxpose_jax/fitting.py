"""Gradient-based geometric pose fitting of a model to an observed point cloud.

A differentiable ICP: the pose is refined by Adam on the mean distance from each
observed point to the nearest point of the posed model. Useful as a geometric
post-refinement of a network's pose, and as a check that the losses' gradients
point the right way. Poses map model to camera, ``x_cam = R x_model + t``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from ctxpose_jax import geometry

__all__ = ["FitResult", "cloud_to_model_distance", "fit_pose_to_cloud"]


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
