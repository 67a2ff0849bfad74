"""The end-to-end model as a NamedTuple of pure functions of ``(params, inputs)``.

``params`` is ``{"trunk": ..., "heads": {type: ...}, "refiners": {type: ...}}``
(Flax variable dicts). Nothing here is jitted: wrap what you call in ``jax.jit`` (``iterations`` static).

    model = pose_model(ModelConfig(num_objects=13, encoder="light"))
    params = jax.jit(model.init)(jax.random.key(0), batch)
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, batch, 2)
    R, t = poses.rotations[-1], poses.translations[-1]   # after 2 refinement iterations

``init`` is jitted too: run eagerly, it compiles each of its operations on its own,
which takes about twice as long.

Conventions: poses map model to camera (``x_cam = R x_model + t``), metres,
quaternions ``(w, x, y, z)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ctxpose_jax.lib3d import geometry
from ctxpose_jax.models.estimator import EstimatorTrunk, apply_heads, check_mode, estimator_heads
from ctxpose_jax.models.precision import check_compute_dtype
from ctxpose_jax.models.refiner import apply_refiners, apply_refiners_to_context, refiner_contexts, refiners


class PoseBatch(NamedTuple):
    """Network inputs for ``B`` object instances (see :class:`~ctxpose_jax.models.estimator.EstimatorTrunk`)."""

    image: jax.Array  #: (B, H, W, 3) normalised colour crops
    points: jax.Array  #: (B, N, 3) observed clouds, camera frame, metres
    choose: jax.Array  #: (B, N) flat pixel indices of the points in the crop
    obj: jax.Array  #: (B,) object indices
    symmetric: jax.Array  #: (B,) whether each object is symmetric

    @classmethod
    def from_batch(cls, batch) -> PoseBatch:
        """The networks' inputs of a data batch (:class:`ctxpose_jax.data.input_pipeline.Batch`, or
        anything with its ``image``, ``points``, ``choose``, ``obj`` and ``symmetric``)."""
        return cls(batch.image, batch.points, batch.choose, batch.obj, batch.symmetric)


class ModelConfig(NamedTuple):
    num_objects: int  #: objects the heads predict for
    encoder: str = "pspnet"  #: "pspnet" (DenseFusion's) or "light"
    mode: str = "context-aware"  #: "context-aware" or "densefusion"
    centre_points: bool = False  #: the geometry branch sees the cloud minus its centroid (the reference: raw)
    #: an extra head branch predicts each point's model-frame coordinates; the pose of
    #: non-symmetric objects is then the weighted rigid fit of those to the cloud
    dense_coordinates: bool = False
    #: precision of the encoder's, fusion's, heads' and refiners' products ("float32" or
    #: "bfloat16" with float32 accumulation); parameters and outputs stay float32
    compute_dtype: str = "float32"


class EstimatorOutput(NamedTuple):
    pred_r: jax.Array  #: (B, N, ROTATION.size) per-point rotations (unnormalised quaternions)
    pred_t: jax.Array  #: (B, N, 3) per-point translation offsets
    pred_c: jax.Array  #: (B, N) confidences
    colour: jax.Array  #: (B, N, 32) colour embedding at the points
    coordinates: jax.Array | None = None  #: (B, N, 3) model-frame coordinates (dense_coordinates only)


class PoseEstimate(NamedTuple):
    rotations: jax.Array  #: (iterations + 1, B, 3, 3): before and after each refinement
    translations: jax.Array  #: (iterations + 1, B, 3)
    confidence: jax.Array  #: (B,) confidence of the chosen hypothesis


class InitialPose(NamedTuple):
    rotation: jax.Array  #: (B, 3, 3) of the most confident hypothesis
    translation: jax.Array  #: (B, 3)
    confidence: jax.Array  #: (B,)
    colour: jax.Array  #: (B, N, 32) colour embedding at the points (the refiner's input)


class Hypotheses(NamedTuple):
    """Several distinct initial poses per sample, the most trusted first."""

    rotations: jax.Array  #: (B, K, 3, 3)
    translations: jax.Array  #: (B, K, 3)
    confidence: jax.Array  #: (B, K) the per-point confidence of each (a coordinate fit: the best point's)
    colour: jax.Array  #: (B, N, 32) colour embedding at the points (the refiner's input)


class PoseModel(NamedTuple):
    init: Callable[..., Any]
    estimate: Callable[..., EstimatorOutput]
    refine: Callable[..., tuple]
    estimate_pose: Callable[..., PoseEstimate]
    initial_pose: Callable[..., InitialPose]
    refine_pose: Callable[..., tuple]
    refiner_context: Callable[..., jax.Array]
    refine_from_context: Callable[..., tuple]
    initial_hypotheses: Callable[..., Hypotheses]


def refinement_loop(refine_fn, R, t, points, colour, iterations: int):
    """Applies the refiner ``iterations`` times with ``lax.scan``, composing each
    residual on the right (``T <- T @ dT``, as DenseFusion). ``refine_fn(local, colour)``
    gets the cloud in the current estimate's frame and ``colour`` unchanged (the colour
    embedding, or whatever of it the caller computed once, such as
    ``PoseModel.refiner_context``). Returns every pose, the initial one first:
    ``(R (iterations + 1, B, 3, 3), t (iterations + 1, B, 3))``."""

    def step(pose, _):
        R, t = pose
        local = (points - t[:, None, :]) @ R
        dq, dt = refine_fn(local, colour)
        pose = geometry.compose_poses(R, t, geometry.ROTATION.to_matrix(dq), dt)
        return pose, pose

    _, (Rs, ts) = jax.lax.scan(step, (R, t), None, length=iterations)
    return jnp.concatenate([R[None], Rs]), jnp.concatenate([t[None], ts])


def coordinate_pose(coordinates, points, confidence):
    """The pose that maps predicted model-frame ``coordinates`` ``(B, N, 3)`` onto the
    observed ``points`` ``(B, N, 3)``, weighted by the per-point ``confidence`` ``(B, N)``
    (:func:`ctxpose_jax.lib3d.geometry.fit_rigid_transform`). No gradient flows through the
    fit: the coordinates learn from their own loss."""
    args = jax.lax.stop_gradient((coordinates, points, confidence))
    return geometry.fit_rigid_transform(*args)


def distinct_poses(R, t, count: int, min_angle: float, min_distance: float):
    """Indices ``(count,)`` of the first ``count`` poses of ``R`` ``(C, 3, 3)``, ``t`` ``(C, 3)``
    (in order of preference) none of which lies within ``min_angle`` degrees *and*
    ``min_distance`` metres of an earlier chosen one; pose 0 is always chosen, and when fewer
    than ``count`` are distinct the rest of the slots repeat it."""
    if R.ndim != 3 or t.shape != R.shape[:1] + (3,):
        raise ValueError(f"R must be (C, 3, 3) and t (C, 3) (vmap over samples), got {R.shape} and {t.shape}")
    cos_min = jnp.cos(jnp.deg2rad(min_angle))

    def consider(i, state):
        chosen, n = state
        cos = (jnp.einsum("kij,ij->k", R[chosen], R[i]) - 1.0) / 2.0
        near = (cos > cos_min) & (jnp.linalg.norm(t[chosen] - t[i], axis=-1) < min_distance)
        take = ~jnp.any(near & (jnp.arange(count) < n)) & (n < count)
        chosen = jnp.where(take & (jnp.arange(count) == n), i, chosen)
        return chosen, n + take.astype(n.dtype)

    chosen, _ = jax.lax.fori_loop(1, R.shape[0], consider, (jnp.zeros(count, jnp.int32), jnp.array(1, jnp.int32)))
    return chosen


def _at(x, index):
    """``x[b, index[b]]`` for ``x`` ``(B, N, ...)`` and ``index`` ``(B,)``, keeping the N axis."""
    return jnp.take_along_axis(x, index.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)


def pose_model(config: ModelConfig) -> PoseModel:
    """Builds the pure functions of a model (see the module docstring).

    ``params`` is ``{"trunk": ..., "heads": {type: ...}, "refiners": {type: ...}}``
    with types ``"symmetric"`` and ``"nonsymmetric"`` (context-aware) or
    ``"shared"`` (densefusion).
    """
    check_mode(config.mode)
    check_compute_dtype(config.compute_dtype)
    dtype = config.compute_dtype
    trunk = EstimatorTrunk(config.encoder, config.centre_points, dtype)
    head_modules = estimator_heads(
        config.num_objects, config.mode, "rtcx" if config.dense_coordinates else "rtc", dtype
    )
    confidence_heads = estimator_heads(
        config.num_objects, config.mode, "cx" if config.dense_coordinates else "c", dtype
    )
    pose_heads = estimator_heads(config.num_objects, config.mode, "rt", dtype)
    refiner_modules = refiners(config.num_objects, config.mode, dtype)

    def init(rng, batch: PoseBatch):
        """Random parameters for inputs shaped like ``batch``."""
        keys = iter(jax.random.split(rng, 1 + 2 * len(head_modules)))
        trunk_vars = trunk.init(next(keys), batch.image, batch.points, batch.choose)
        # The heads' and refiners' parameters depend on the trunk's output shapes
        # only: no second forward pass of the encoder.
        shapes = jax.eval_shape(trunk.apply, trunk_vars, batch.image, batch.points, batch.choose)
        features, colour = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return {
            "trunk": trunk_vars,
            "heads": {n: m.init(next(keys), features, batch.obj) for n, m in head_modules.items()},
            "refiners": {n: m.init(next(keys), batch.points, colour, batch.obj) for n, m in refiner_modules.items()},
        }

    def estimate(params, batch: PoseBatch, train: bool = False, rng: jax.Array | None = None):
        """Per-point hypotheses of every point. ``train=True`` enables dropout,
        which needs ``rng``."""
        if train and rng is None:
            raise ValueError("train=True needs an explicit rng for dropout")
        rngs = {"dropout": rng} if train else {}
        features, colour = trunk.apply(params["trunk"], batch.image, batch.points, batch.choose, train=train, rngs=rngs)
        out = apply_heads(config.mode, head_modules, params["heads"], features, batch.obj, batch.symmetric)
        return EstimatorOutput(out["r"], out["t"], out["c"], colour, out.get("x"))

    def refine(params, points, colour, obj, symmetric):
        """One refiner call: residual ``(quaternion (B, 4), translation (B, 3))``;
        :func:`refine_from_context` of :func:`refiner_context`."""
        return apply_refiners(config.mode, refiner_modules, params["refiners"], points, colour, obj, symmetric)

    def refiner_context(params, colour, symmetric):
        """The part of every refiner call that the points do not change, ``(B, N, 512)``
        from the colour embedding ``(B, N, 32)``: compute it once for several calls."""
        return refiner_contexts(config.mode, refiner_modules, params["refiners"], colour, symmetric)

    def refine_from_context(params, points, context, obj, symmetric):
        """:func:`refine` with the colour's part given by :func:`refiner_context`."""
        return apply_refiners_to_context(
            config.mode, refiner_modules, params["refiners"], points, context, obj, symmetric
        )

    def initial_pose(params, batch: PoseBatch) -> InitialPose:
        """The estimator's most confident hypothesis per sample.

        Computes the same poses as :func:`estimate` followed by an argmax of the
        confidences, but evaluates the rotation and translation branches at the
        chosen point only (a third of the heads' work). With ``dense_coordinates``,
        non-symmetric objects take the pose of :func:`coordinate_pose` instead
        (symmetric ones keep the hypothesis: their coordinates are ambiguous).
        """
        features, colour = trunk.apply(params["trunk"], batch.image, batch.points, batch.choose)
        out = apply_heads(config.mode, confidence_heads, params["heads"], features, batch.obj, batch.symmetric)
        c = out["c"]
        best = jnp.argmax(c, axis=1)
        rt = apply_heads(config.mode, pose_heads, params["heads"], features.at_points(best), batch.obj, batch.symmetric)
        R = geometry.ROTATION.to_matrix(rt["r"][:, 0])
        t = _at(batch.points, best)[:, 0] + rt["t"][:, 0]
        if config.dense_coordinates:
            R_fit, t_fit = coordinate_pose(out["x"], batch.points, c)
            use_fit = ~batch.symmetric
            R, t = jnp.where(use_fit[:, None, None], R_fit, R), jnp.where(use_fit[:, None], t_fit, t)
        return InitialPose(R, t, _at(c, best)[:, 0], colour)

    def refine_pose(params, batch: PoseBatch, initial: InitialPose, iterations: int = 2):
        """``iterations`` refinement steps from ``initial``: every pose, the initial
        one first, ``(R (iterations + 1, B, 3, 3), t (iterations + 1, B, 3))``."""
        context = refiner_context(params, initial.colour, batch.symmetric)
        refine_fn = lambda local, context: refine_from_context(params, local, context, batch.obj, batch.symmetric)
        return refinement_loop(refine_fn, initial.rotation, initial.translation, batch.points, context, iterations)

    def initial_hypotheses(
        params, batch: PoseBatch, count: int = 5, candidates: int = 32, min_angle: float = 10.0,
        min_distance: float = 0.01,
    ) -> Hypotheses:  # fmt: skip
        """``count`` distinct initial poses per sample: the per-point hypotheses of the
        ``candidates`` most confident points, most confident first, of which those within
        ``min_angle`` degrees and ``min_distance`` metres of a more confident one are left out
        (:func:`distinct_poses`). With ``dense_coordinates``, a non-symmetric object's first
        hypothesis is :func:`coordinate_pose` (:func:`initial_pose`'s), the per-point ones follow.
        Hypothesis 0 is always :func:`initial_pose`'s pose."""
        if not 1 <= count <= candidates <= batch.points.shape[1]:
            raise ValueError(
                f"need 1 <= count <= candidates <= points, got {count}, {candidates}, {batch.points.shape[1]}"
            )
        features, colour = trunk.apply(params["trunk"], batch.image, batch.points, batch.choose)
        out = apply_heads(config.mode, confidence_heads, params["heads"], features, batch.obj, batch.symmetric)
        c = out["c"]
        top_c, top = jax.lax.top_k(c, candidates)
        rt = apply_heads(config.mode, pose_heads, params["heads"], features.at_points(top), batch.obj, batch.symmetric)
        R = geometry.ROTATION.to_matrix(rt["r"])
        t = jnp.take_along_axis(batch.points, top[..., None], axis=1) + rt["t"]
        if config.dense_coordinates:
            R_fit, t_fit = coordinate_pose(out["x"], batch.points, c)
            use_fit = ~batch.symmetric
            # The fit first, then the per-point poses (the last candidate drops out).
            R = jnp.where(use_fit[:, None, None, None], jnp.concatenate([R_fit[:, None], R[:, :-1]], 1), R)
            t = jnp.where(use_fit[:, None, None], jnp.concatenate([t_fit[:, None], t[:, :-1]], 1), t)
            top_c = jnp.where(use_fit[:, None], jnp.concatenate([top_c[:, :1], top_c[:, :-1]], 1), top_c)
        pick = jax.vmap(lambda R, t: distinct_poses(R, t, count, min_angle, min_distance))(R, t)
        take = lambda x: jnp.take_along_axis(x, pick.reshape(pick.shape + (1,) * (x.ndim - 2)), axis=1)
        return Hypotheses(take(R), take(t), take(top_c), colour)

    def estimate_pose(params, batch: PoseBatch, iterations: int = 2) -> PoseEstimate:
        """:func:`initial_pose` then :func:`refine_pose`."""
        initial = initial_pose(params, batch)
        Rs, ts = refine_pose(params, batch, initial, iterations)
        return PoseEstimate(Rs, ts, initial.confidence)

    return PoseModel(
        init, estimate, refine, estimate_pose, initial_pose, refine_pose, refiner_context, refine_from_context,
        initial_hypotheses,
    )  # fmt: skip
