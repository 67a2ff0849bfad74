"""Poses verified against the depth: several hypotheses per object, each refined (and fitted
by ICP), scored by how well it explains the observed depth
(:func:`ctxpose_jax.lib3d.depth_fit.depth_fit`), the best kept with its score.

One network pass gives per-point poses; :meth:`PoseModel.initial_hypotheses
<ctxpose_jax.models.pose_model.pose_model>` picks ``K`` distinct ones, the most confident
first, and :func:`with_turns` adds each turned by 180 degrees about the model's three axes
(objects that look alike from both ends are the networks' commonest gross error). The
refiner (its ``lax.scan``, the colour context computed once per object) and ICP run on all of
them as one batch, and the fit score of each decides. The score of the chosen pose is the
detection's ``score`` in ``[0, 1]``: a caller rejects detections below a threshold
(:data:`MIN_SCORE`). Pure; jit the call (the configuration, ``iterations`` and
``icp_iterations`` static).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ctxpose_jax.lib3d import icp
from ctxpose_jax.lib3d.depth_fit import DepthWindow, FitScore, depth_fit
from ctxpose_jax.models import Hypotheses, PoseBatch, PoseModel, refinement_loop

__all__ = ["VerificationConfig", "VerifiedPoses", "MIN_SCORE", "TURNS", "with_turns", "candidate_hypotheses",
           "refine_and_score", "verified_poses"]  # fmt: skip

#: a detection whose best fit score is below this is reported lost ("no fit to depth"); chosen on
#: held-out synthetic scenes (docs/inference.md)
MIN_SCORE = 0.2


class VerificationConfig(NamedTuple):
    hypotheses: int = 2  #: distinct poses of the network per object (1: its own pose alone, still scored)
    #: also each of them turned by 180 degrees about each of the model's axes (4 times the hypotheses):
    #: the confusions of objects that look alike from both ends
    turns: bool = True
    candidates: int = 32  #: the most confident points whose poses the hypotheses are chosen from
    min_angle: float = 10.0  #: degrees: two hypotheses this close in rotation ...
    min_distance: float = 0.01  #: ... and this close (metres) in translation count as one
    tolerance: float = 0.01  #: metres: a model point this close to the observed depth is an inlier
    min_score: float = MIN_SCORE  #: detections whose best score is lower are rejected
    #: cells of the side of the depth window a pose is scored on (PipelineConfig.fit_window of the samples)
    window: int = 64
    #: ICP iterations every hypothesis gets, on coarse_points of the model points, before the scores choose;
    #: the chosen one gets the rest of the ICP iterations on all points, and its final pose is scored again
    coarse_icp: int = 10
    coarse_points: int = 500  #: model points of the coarse ICP
    #: metres: a segmenter's region is also tried as its largest part without a depth step larger than
    #: this between neighbouring pixels (:func:`ctxpose_jax.segmentation.depth_parts.largest_smooth_part`),
    #: and the better-fitting pose kept: masks that spill over their object's outline; 0: the region alone
    region_depth_step: float = 0.01


class VerifiedPoses(NamedTuple):
    rotations: jax.Array  #: (stages, B, 3, 3) the chosen hypothesis before and after each refinement (then ICP)
    translations: jax.Array  #: (stages, B, 3)
    confidence: jax.Array  #: (B,) the network's confidence of the chosen hypothesis
    score: jax.Array  #: (B,) the fit score of its final pose (FitScore.score)
    fit: FitScore  #: (B,) every part of that fit score
    hypothesis_scores: jax.Array  #: (B, K) the fit score of every hypothesis after the coarse ICP
    chosen: jax.Array  #: (B,) int32 the chosen hypothesis (0: the network's own pose)


def _repeat(x, count):
    return jnp.repeat(x, count, axis=0)


#: the identity and the turns by 180 degrees about the model's x, y and z axes
TURNS = jnp.array([jnp.eye(3), jnp.diag(jnp.array([1.0, -1, -1])), jnp.diag(jnp.array([-1.0, 1, -1])),
                   jnp.diag(jnp.array([-1.0, -1, 1]))])  # fmt: skip


def with_turns(hypotheses: Hypotheses) -> Hypotheses:
    """``hypotheses`` followed by each of them turned by the :data:`TURNS` about the model's
    axes (``R @ turn``; the model's origin, its centre in BOP models, stays in place):
    ``(B, 4 K)`` hypotheses, the originals first."""
    rotations = jnp.einsum("bkij,njl->bnkil", hypotheses.rotations, TURNS.astype(hypotheses.rotations.dtype))
    b, k = hypotheses.rotations.shape[:2]
    tile = lambda x: jnp.tile(x, (1, 4) + (1,) * (x.ndim - 2))
    return hypotheses._replace(rotations=rotations.reshape(b, 4 * k, 3, 3), translations=tile(hypotheses.translations),
                               confidence=tile(hypotheses.confidence))  # fmt: skip


def refine_and_score(
    model: PoseModel,
    params,
    batch: PoseBatch,
    hypotheses: Hypotheses,
    window: DepthWindow,
    model_points: jax.Array,
    config: VerificationConfig = VerificationConfig(),
    iterations: int = 2,
    icp_iterations: int = 0,
) -> VerifiedPoses:
    """Refines every hypothesis (``iterations`` refiner steps, then ``config.coarse_icp`` ICP
    iterations of the first ``config.coarse_points`` of ``model_points`` ``(B, M, 3)``), scores
    them against ``window`` (``(B, ...)`` :class:`DepthWindow`), keeps each sample's best
    (ties: the earlier), runs the rest of the ``icp_iterations`` on it with every model point
    and scores its final pose again."""
    b, k = hypotheses.rotations.shape[:2]
    if model_points.ndim != 3 or model_points.shape[0] != b or model_points.shape[-1] != 3:
        raise ValueError(f"model_points must be (B={b}, M, 3), got {model_points.shape}")
    context = _repeat(model.refiner_context(params, hypotheses.colour, batch.symmetric), k)
    points, obj, symmetric = _repeat(batch.points, k), _repeat(batch.obj, k), _repeat(batch.symmetric, k)
    refine_fn = lambda local, ctx: model.refine_from_context(params, local, ctx, obj, symmetric)
    Rs, ts = refinement_loop(
        refine_fn, hypotheses.rotations.reshape(b * k, 3, 3), hypotheses.translations.reshape(b * k, 3), points,
        context, iterations,
    )  # fmt: skip
    score = jax.vmap(lambda R, t, m, c, w: depth_fit(R, t, m, c, w, config.tolerance))
    coarse = min(config.coarse_icp, icp_iterations)
    R_k, t_k = Rs[-1], ts[-1]
    mp = _repeat(model_points, k)
    if coarse:
        fitted = icp.icp_each(R_k, t_k, points, mp[:, : config.coarse_points], coarse)
        R_k, t_k = fitted.rotation, fitted.translation
    scores = score(R_k, t_k, mp, points, jax.tree.map(lambda x: _repeat(x, k), window)).score.reshape(b, k)
    chosen = jnp.argmax(scores, axis=1).astype(jnp.int32)
    flat = jnp.arange(b) * k + chosen
    Rs, ts, R_best, t_best = Rs[:, flat], ts[:, flat], R_k[flat], t_k[flat]
    if icp_iterations > coarse:
        fitted = icp.icp_each(R_best, t_best, batch.points, model_points, icp_iterations - coarse)
        R_best, t_best = fitted.rotation, fitted.translation
    if icp_iterations:
        Rs, ts = jnp.concatenate([Rs, R_best[None]]), jnp.concatenate([ts, t_best[None]])
    final = score(R_best, t_best, model_points, batch.points, window)
    return VerifiedPoses(
        Rs,
        ts,
        jnp.take_along_axis(hypotheses.confidence, chosen[:, None], axis=1)[:, 0],
        final.score,
        final,
        scores,
        chosen,
    )


def candidate_hypotheses(model: PoseModel, params, batch: PoseBatch, config: VerificationConfig) -> Hypotheses:
    """The hypotheses ``config`` asks for: :meth:`initial_hypotheses` (``config.hypotheses``
    distinct network poses), and with ``config.turns`` each also turned (:func:`with_turns`):
    ``(B, K)`` or ``(B, 4 K)``. Jit it with ``config`` static."""
    hypotheses = model.initial_hypotheses(
        params, batch, config.hypotheses, config.candidates, config.min_angle, config.min_distance
    )
    return with_turns(hypotheses) if config.turns else hypotheses


def verified_poses(
    model: PoseModel,
    params,
    batch: PoseBatch,
    window: DepthWindow,
    model_points: jax.Array,
    config: VerificationConfig = VerificationConfig(),
    iterations: int = 2,
    icp_iterations: int = 0,
) -> VerifiedPoses:
    """:func:`candidate_hypotheses` then :func:`refine_and_score`."""
    hypotheses = candidate_hypotheses(model, params, batch, config)
    return refine_and_score(model, params, batch, hypotheses, window, model_points, config, iterations, icp_iterations)
