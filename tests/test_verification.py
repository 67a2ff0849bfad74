"""Pose hypotheses (``PoseModel.initial_hypotheses``, ``distinct_poses``) and their
verification against the depth (``pose/verification.py``): the hypotheses are distinct and
the network's own pose comes first, the verified pose is the best-scoring refined one, and
the whole computation runs jitted and batched."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_models import random_batch

from ctxpose_jax.lib3d import geometry
from ctxpose_jax.lib3d.depth_fit import DepthWindow
from ctxpose_jax.models import ModelConfig, distinct_poses, pose_model
from ctxpose_jax.pose import verification


def _rotation(axis, degrees):
    axis = jnp.asarray(axis, jnp.float32)
    return geometry.axis_angle_to_matrix(axis / jnp.linalg.norm(axis), jnp.deg2rad(jnp.float32(degrees)))


def test_distinct_poses_skips_near_duplicates_and_fills_with_the_first():
    R = jnp.stack([_rotation((0, 0, 1), a) for a in (0, 3, 40, 41, 90, 0)])
    t = jnp.zeros((6, 3)).at[5].set([0.05, 0, 0])  # the last: the first's rotation, 5 cm away
    chosen = jax.jit(distinct_poses, static_argnums=(2, 3, 4))(R, t, 4, 10.0, 0.01)
    np.testing.assert_array_equal(chosen, [0, 2, 4, 5])
    np.testing.assert_array_equal(distinct_poses(R, t, 3, 10.0, 0.01), [0, 2, 4])
    # Near in rotation but not in translation, or the other way round: distinct.
    np.testing.assert_array_equal(distinct_poses(R[:2], t[:2], 2, 10.0, 0.01), [0, 0])  # one distinct: repeated
    np.testing.assert_array_equal(distinct_poses(R[:2], t[:2], 2, 1.0, 0.01), [0, 1])
    with pytest.raises(ValueError, match="R must be"):
        distinct_poses(R[0], t[0], 2, 10.0, 0.01)


# The dense-coordinates variant compiles a second pose model: the fast suite checks the per-point one.
@pytest.fixture(
    scope="module",
    params=[pytest.param(False, id="per-point"), pytest.param(True, id="dense-coordinates", marks=pytest.mark.slow)],
)
def coordinate_model(request):
    config = ModelConfig(5, "light", "context-aware", centre_points=True, dense_coordinates=request.param)
    model = pose_model(config)
    batch = random_batch()
    params = jax.jit(model.init)(jax.random.key(0), batch)
    # Perturb the heads' output layers, so that the per-point poses differ from point to point.
    keys = iter(jax.random.split(jax.random.key(1), 1000))
    perturb = lambda path, x: x + 0.05 * jax.random.normal(next(keys), x.shape) if "_out" in str(path) else x
    noisy = jax.tree_util.tree_map_with_path(lambda path, x: perturb(jax.tree_util.keystr(path), x), params)
    return model, noisy, batch


def test_hypotheses_start_with_the_networks_pose_and_are_distinct(coordinate_model):
    model, params, batch = coordinate_model
    hyps = jax.jit(model.initial_hypotheses, static_argnums=(2, 3, 4, 5))(params, batch, 4, 32, 10.0, 0.01)
    b = batch.points.shape[0]
    assert hyps.rotations.shape == (b, 4, 3, 3) and hyps.translations.shape == (b, 4, 3)
    assert hyps.confidence.shape == (b, 4) and hyps.colour.shape[:2] == batch.points.shape[:2]
    initial = jax.jit(model.initial_pose)(params, batch)
    np.testing.assert_allclose(hyps.rotations[:, 0], initial.rotation, atol=1e-5)
    np.testing.assert_allclose(hyps.translations[:, 0], initial.translation, atol=1e-6)
    for s in range(b):
        for i in range(4):
            for j in range(i):
                angle = float(metrics_angle(hyps.rotations[s, i], hyps.rotations[s, j]))
                far = float(jnp.linalg.norm(hyps.translations[s, i] - hyps.translations[s, j]))
                assert angle >= 10.0 or far >= 0.01 or bool(jnp.all(hyps.rotations[s, i] == hyps.rotations[s, 0]))
    with pytest.raises(ValueError, match="count <= candidates"):
        model.initial_hypotheses(params, batch, 4, 2)


def metrics_angle(Ra, Rb):
    cos = (jnp.trace(Ra.T @ Rb) - 1.0) / 2.0
    return jnp.rad2deg(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))


def _windows(batch, size=16):
    """Depth windows in which every hypothesis is checkable: the depth of the cloud's mean."""
    b = batch.points.shape[0]
    depth = jnp.broadcast_to(jnp.mean(batch.points[..., 2], axis=1)[:, None, None], (b, size, size))
    K = jnp.broadcast_to(jnp.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]]), (b, 3, 3))
    ones = jnp.ones((b, size, size))
    return DepthWindow(depth, depth, ones, ones, jnp.broadcast_to(jnp.array([0.0, 0, 64, 64]), (b, 4)), K)


@pytest.mark.slow
def test_verified_pose_is_the_best_scoring_refined_hypothesis(coordinate_model):
    model, params, batch = coordinate_model
    windows = _windows(batch)
    model_points = batch.points - jnp.mean(batch.points, axis=1, keepdims=True)
    run = jax.jit(functools.partial(verification.verified_poses, model), static_argnums=(4, 5, 6))
    config = verification.VerificationConfig(hypotheses=4, turns=False)
    out = run(params, batch, windows, model_points, config, 2, 3)
    b = batch.points.shape[0]
    assert out.rotations.shape == (4, b, 3, 3) and out.translations.shape == (4, b, 3)  # 0, 1, 2 it., ICP
    assert out.hypothesis_scores.shape == (b, 4) and out.score.shape == (b,)
    np.testing.assert_array_equal(out.chosen, jnp.argmax(out.hypothesis_scores, axis=1))
    np.testing.assert_allclose(out.score, jnp.max(out.hypothesis_scores, axis=1))
    assert bool(jnp.all((out.score >= 0) & (out.score <= 1)))
    # Each hypothesis alone, refined and scored the same way, gives its column of the scores.
    hyps = model.initial_hypotheses(params, batch, 4, config.candidates, config.min_angle, config.min_distance)
    for k in range(4):
        one = hyps._replace(rotations=hyps.rotations[:, k : k + 1], translations=hyps.translations[:, k : k + 1],
                            confidence=hyps.confidence[:, k : k + 1])  # fmt: skip
        alone = verification.refine_and_score(model, params, batch, one, windows, model_points, config, 2, 3)
        np.testing.assert_allclose(alone.score, out.hypothesis_scores[:, k], atol=1e-5)
        chose_k = np.asarray(out.chosen) == k
        np.testing.assert_allclose(np.asarray(alone.rotations)[:, chose_k], np.asarray(out.rotations)[:, chose_k],
                                   atol=1e-5)  # fmt: skip
    with pytest.raises(ValueError, match="model_points must be"):
        verification.refine_and_score(model, params, batch, hyps, windows, model_points[:1], config, 2)


def test_one_hypothesis_is_the_networks_pose_scored(coordinate_model):
    model, params, batch = coordinate_model
    windows = _windows(batch)
    model_points = batch.points - jnp.mean(batch.points, axis=1, keepdims=True)
    run = jax.jit(functools.partial(verification.verified_poses, model), static_argnums=(4, 5))
    one = run(params, batch, windows, model_points, verification.VerificationConfig(hypotheses=1), 2)
    plain = jax.jit(model.estimate_pose, static_argnums=2)(params, batch, 2)
    np.testing.assert_allclose(one.rotations, plain.rotations, atol=1e-5)
    np.testing.assert_allclose(one.translations, plain.translations, atol=1e-6)
    np.testing.assert_array_equal(one.chosen, 0)


def test_turns_add_each_hypothesis_turned_about_the_model_axes():
    from ctxpose_jax.models import Hypotheses

    R = jnp.stack([_rotation((1, 2, 3), 30), _rotation((0, 1, 0), 70)])[None]  # (1, 2, 3, 3)
    t = jnp.array([[[0.1, 0.0, 0.5], [0.0, 0.1, 0.6]]])
    hyps = Hypotheses(R, t, jnp.array([[0.9, 0.4]]), jnp.zeros((1, 8, 32)))
    turned = verification.with_turns(hyps)
    assert turned.rotations.shape == (1, 8, 3, 3) and turned.translations.shape == (1, 8, 3)
    np.testing.assert_allclose(turned.rotations[0, :2], R[0])  # the originals first
    for n, turn in enumerate(verification.TURNS):
        for k in range(2):
            np.testing.assert_allclose(turned.rotations[0, 2 * n + k], R[0, k] @ turn, atol=1e-6)
            np.testing.assert_allclose(turned.translations[0, 2 * n + k], t[0, k])
            assert float(turned.confidence[0, 2 * n + k]) == pytest.approx(float(hyps.confidence[0, k]))
    # Each turn is a proper rotation by 180 degrees.
    for turn in verification.TURNS[1:]:
        np.testing.assert_allclose(turn @ turn.T, jnp.eye(3)) and np.testing.assert_allclose(jnp.linalg.det(turn), 1.0)
        assert float(metrics_angle(turn, jnp.eye(3))) == pytest.approx(180.0, abs=1e-3)


def test_the_candidates_are_the_distinct_poses_and_with_turns_their_turns(coordinate_model):
    model, params, batch = coordinate_model
    plain = verification.VerificationConfig(hypotheses=2, turns=False)
    run = jax.jit(functools.partial(verification.candidate_hypotheses, model), static_argnames=("config",))
    distinct = run(params, batch, config=plain)
    hypotheses = jax.jit(model.initial_hypotheses, static_argnums=(2, 3, 4, 5))
    expected = hypotheses(params, batch, 2, plain.candidates, plain.min_angle, plain.min_distance)
    np.testing.assert_allclose(distinct.rotations, expected.rotations, atol=1e-6)
    turned = run(params, batch, config=plain._replace(turns=True))  # the Predictor's default, turns on
    assert turned.rotations.shape == (batch.points.shape[0], 8, 3, 3)
    np.testing.assert_allclose(turned.rotations, verification.with_turns(expected).rotations, atol=1e-6)
