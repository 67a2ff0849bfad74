"""The end-to-end model as a NamedTuple of pure functions of ``(params, inputs)``.

``params`` is ``{"estimator": ..., "refiner": ...}`` (Flax variable dicts). Nothing
here is jitted: wrap what you call in ``jax.jit`` (``iterations`` static).

    model = pose_model(ModelConfig(num_objects=13, encoder="light"))
    params = model.init(jax.random.key(0), batch)
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, batch, 2)
    R, t = poses.rotations[-1], poses.translations[-1]   # after 2 refinement iterations

Conventions: poses map model to camera (``x_cam = R x_model + t``), metres,
quaternions ``(w, x, y, z)``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ctxpose_jax import geometry
from ctxpose_jax.models.estimator import PoseEstimator, check_mode
from ctxpose_jax.models.refiner import PoseRefiner


class PoseBatch(NamedTuple):
    """Network inputs for ``B`` object instances (see :class:`PoseEstimator`)."""

    image: jax.Array  #: (B, H, W, 3) normalised colour crops
    points: jax.Array  #: (B, N, 3) observed clouds, camera frame, metres
    choose: jax.Array  #: (B, N) flat pixel indices of the points in the crop
    obj: jax.Array  #: (B,) object indices
    symmetric: jax.Array  #: (B,) whether each object is symmetric


class ModelConfig(NamedTuple):
    num_objects: int  #: objects the heads predict for
    encoder: str = "pspnet"  #: "pspnet" (DenseFusion's) or "light"
    mode: str = "context-aware"  #: "context-aware" or "densefusion"


class EstimatorOutput(NamedTuple):
    pred_r: jax.Array  #: (B, N, 4) per-point quaternions (unnormalised)
    pred_t: jax.Array  #: (B, N, 3) per-point translation offsets
    pred_c: jax.Array  #: (B, N) confidences
    colour: jax.Array  #: (B, N, 32) colour embedding at the points


class PoseEstimate(NamedTuple):
    rotations: jax.Array  #: (iterations + 1, B, 3, 3): before and after each refinement
    translations: jax.Array  #: (iterations + 1, B, 3)
    confidence: jax.Array  #: (B,) confidence of the chosen hypothesis


class PoseModel(NamedTuple):
    init: Callable[..., Any]
    estimate: Callable[..., EstimatorOutput]
    refine: Callable[..., tuple]
    estimate_pose: Callable[..., PoseEstimate]


def most_confident(out: EstimatorOutput, points: jax.Array):
    """The most confident hypothesis per sample: ``(R (B, 3, 3), t (B, 3), c (B,))``."""
    best = jnp.argmax(out.pred_c, axis=1)
    pick = lambda x: jnp.take_along_axis(x, best[:, None, None], axis=1)[:, 0]
    q = pick(out.pred_r)
    t = pick(points) + pick(out.pred_t)
    c = jnp.take_along_axis(out.pred_c, best[:, None], axis=1)[:, 0]
    return geometry.quaternion_to_matrix(q), t, c


def refinement_loop(refine_fn, R, t, points, colour, iterations: int):
    """Applies the refiner ``iterations`` times with ``lax.scan``, composing each
    residual on the right (``T <- T @ dT``, as DenseFusion). Returns every pose,
    the initial one first: ``(R (iterations + 1, B, 3, 3), t (iterations + 1, B, 3))``."""

    def step(pose, _):
        R, t = pose
        local = (points - t[:, None, :]) @ R
        dq, dt = refine_fn(local, colour)
        pose = geometry.compose_poses(R, t, geometry.quaternion_to_matrix(dq), dt)
        return pose, pose

    _, (Rs, ts) = jax.lax.scan(step, (R, t), None, length=iterations)
    return jnp.concatenate([R[None], Rs]), jnp.concatenate([t[None], ts])


def pose_model(config: ModelConfig) -> PoseModel:
    """Builds the pure functions of a model (see the module docstring)."""
    check_mode(config.mode)
    estimator = PoseEstimator(config.num_objects, config.encoder, config.mode)
    refiner = PoseRefiner(config.num_objects, config.mode)

    def init(rng, batch: PoseBatch):
        """Random parameters for inputs shaped like ``batch``."""
        k_est, k_ref = jax.random.split(rng)
        est_vars = estimator.init(k_est, *batch)
        out = EstimatorOutput(*estimator.apply(est_vars, *batch))
        ref_vars = refiner.init(k_ref, batch.points, out.colour, batch.obj, batch.symmetric)
        return {"estimator": est_vars, "refiner": ref_vars}

    def estimate(params, batch: PoseBatch, train: bool = False, rng: Optional[jax.Array] = None):
        """Per-point hypotheses. ``train=True`` enables dropout, which needs ``rng``."""
        if train and rng is None:
            raise ValueError("train=True needs an explicit rng for dropout")
        rngs = {"dropout": rng} if train else {}
        return EstimatorOutput(*estimator.apply(params["estimator"], *batch, train=train, rngs=rngs))

    def refine(params, points, colour, obj, symmetric):
        """One refiner call: residual ``(quaternion (B, 4), translation (B, 3))``."""
        return refiner.apply(params["refiner"], points, colour, obj, symmetric)

    def estimate_pose(params, batch: PoseBatch, iterations: int = 2) -> PoseEstimate:
        """Estimator, best hypothesis, then ``iterations`` refinement steps."""
        out = estimate(params, batch)
        R, t, c = most_confident(out, batch.points)
        refine_fn = lambda local, colour: refine(params, local, colour, batch.obj, batch.symmetric)
        Rs, ts = refinement_loop(refine_fn, R, t, batch.points, out.colour, iterations)
        return PoseEstimate(Rs, ts, c)

    return PoseModel(init, estimate, refine, estimate_pose)
