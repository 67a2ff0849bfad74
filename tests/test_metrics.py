import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax import metrics

METRIC_KEYS = ["add", "adi", "mssd", "mspd", "re", "te", "proj"]


def evaluate_metric(name, v, oid, sel):
    R_est, t_est, R_gt, t_gt = (jnp.asarray(v[k][sel]) for k in ("R_est", "t_est", "R_gt", "t_gt"))
    pts = jnp.asarray(v[f"pts_{oid}"])
    sym = (jnp.asarray(v[f"sym_R_{oid}"]), jnp.asarray(v[f"sym_t_{oid}"]))
    K = jnp.asarray(v["K"])
    calls = {
        "add": lambda: metrics.add(R_est, t_est, R_gt, t_gt, pts),
        "adi": lambda: metrics.adds(R_est, t_est, R_gt, t_gt, pts),
        "mssd": lambda: metrics.mssd(R_est, t_est, R_gt, t_gt, pts, *sym),
        "mspd": lambda: metrics.mspd(R_est, t_est, R_gt, t_gt, K, pts, *sym),
        "re": lambda: metrics.rotation_error(R_est, R_gt),
        "te": lambda: metrics.translation_error(t_est, t_gt),
        "proj": lambda: metrics.projection_error(R_est, t_est, R_gt, t_gt, K, pts),
    }
    return np.asarray(calls[name]())


def max_relative_error(v, name, cast):
    worst = 0.0
    for oid in np.unique(v["obj_id"]):
        sel = v["obj_id"] == oid
        got = evaluate_metric(name, {k: cast(x) for k, x in v.items()}, oid, sel)
        ref = v[name][sel]
        worst = max(worst, float(np.max(np.abs(got - ref) / np.abs(ref))))
    return worst


@pytest.mark.parametrize("name", METRIC_KEYS)
def test_bop_toolkit_values_float64(bop_vectors, name):
    with jax.enable_x64(True):
        assert max_relative_error(bop_vectors, name, lambda x: x) < 1e-6


@pytest.mark.parametrize("name", METRIC_KEYS)
def test_bop_toolkit_values_float32(bop_vectors, name):
    cast = lambda x: x.astype(np.float32) if x.dtype == np.float64 else x
    assert max_relative_error(bop_vectors, name, cast) < 1e-4


def test_symmetric_twins_score_as_bop_says(bop_vectors):
    # The first 4 cases of each symmetric object are symmetric twins of the GT.
    v = bop_vectors
    sel = np.flatnonzero(v["obj_id"] == 10)[:4]
    mask = np.zeros_like(v["obj_id"], bool)
    mask[sel] = True
    assert np.all(evaluate_metric("add", v, 10, mask) > 0.1 * v["diameter_10"])
    assert np.all(evaluate_metric("adi", v, 10, mask) < 0.1 * v["diameter_10"])


def test_symmetry_transformations_match_bop(bop_vectors, lmo_path):
    import json

    info = json.loads((lmo_path / "models_eval" / "models_info.json").read_text())
    for oid in (1, 10, 11):
        R, t = metrics.symmetry_transformations(info[str(oid)], max_sym_disc_step=0.01)
        np.testing.assert_allclose(R, bop_vectors[f"sym_R_{oid}"], atol=1e-12)
        np.testing.assert_allclose(t, bop_vectors[f"sym_t_{oid}"], atol=1e-9)
    cylinder = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    R, t = metrics.symmetry_transformations(cylinder, 0.01)
    np.testing.assert_allclose(R, bop_vectors["sym_R_99"], atol=1e-12)
    np.testing.assert_allclose(R[0], np.eye(3))


def test_symmetry_transformations_combine_and_scale():
    info = {
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 5]}],
    }
    R, t = metrics.symmetry_transformations(info, max_sym_disc_step=0.5, unit_scale=0.001)
    assert R.shape == (2 * 7, 3, 3) and t.shape == (14, 3)
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # Every transformation maps the object's symmetry axis point (0, 0, 5) mm onto
    # the axis: rotations about z through the offset keep it fixed.
    np.testing.assert_allclose(t[:7], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="symmetries_discrete\\[0\\]"):
        metrics.symmetry_transformations({"symmetries_discrete": [[1, 0, 0]]})


def test_metrics_are_batched_over_hypotheses_and_jit():
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.standard_normal((100, 3)) * 0.05, jnp.float32)
    R = jnp.broadcast_to(jnp.eye(3), (6, 5, 3, 3))
    t = jnp.asarray(rng.standard_normal((6, 5, 3)) * 0.01, jnp.float32)
    e = jax.jit(metrics.add)(R, t, jnp.eye(3), jnp.zeros(3), pts)
    assert e.shape == (6, 5)
    np.testing.assert_allclose(e, np.linalg.norm(t, axis=-1), rtol=1e-5)
    assert jax.jit(metrics.adds)(R, t, jnp.eye(3), jnp.zeros(3), pts).shape == (6, 5)
    with pytest.raises(ValueError, match="pts must have shape"):
        metrics.add(R, t, jnp.eye(3), jnp.zeros(3), pts[None])
    with pytest.raises(ValueError, match="t_est"):
        metrics.add(R, t[..., :2], jnp.eye(3), jnp.zeros(3), pts)


def test_adds_memory_is_bounded():
    """500 hypotheses x 500 model points x 500 points in well under 1 GiB."""
    pts = jnp.zeros((500, 3), jnp.float32)
    R = jnp.zeros((500, 3, 3), jnp.float32)
    t = jnp.zeros((500, 3), jnp.float32)
    compiled = jax.jit(metrics.adds).lower(R, t, jnp.eye(3), jnp.zeros(3), pts).compile()
    stats = compiled.memory_analysis()
    extra = stats.temp_size_in_bytes + stats.output_size_in_bytes
    assert extra < 2**30 / 4, f"ADD-S needs {extra / 2**20:.0f} MiB of temporaries"


def test_accuracy_and_auc():
    errors = jnp.array([0.0, 0.005, 0.02, 0.2])
    assert float(metrics.accuracy_below_diameter(errors, jnp.array([0.1, 0.1, 0.1, 0.1]))) == 0.5
    assert float(metrics.accuracy(errors, 0.03)) == 0.75
    # Exact area for the empirical curve: mean of max(0, 1 - e / 0.1).
    np.testing.assert_allclose(metrics.auc(errors, 0.1), (1 + 0.95 + 0.8 + 0) / 4, rtol=1e-6)
    grid = np.linspace(0, 0.1, 100001)
    numeric = np.mean([(np.asarray(errors) < g).mean() for g in grid])
    np.testing.assert_allclose(metrics.auc(errors, 0.1), numeric, atol=1e-4)
