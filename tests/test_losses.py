import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from ctxpose_jax.lib3d import geometry
from ctxpose_jax.pose import losses

CASES = [("nonsym", False), ("sym", True)]


def case_arrays(vectors, case):
    return lambda key: jnp.asarray(vectors[f"{case}_{key}"])


@pytest.mark.parametrize("case,symmetric", CASES)
@pytest.mark.parametrize("traced", [False, True])
def test_estimator_loss_matches_reference(parity_vectors, case, symmetric, traced):
    g = case_arrays(parity_vectors, case)
    sym = jnp.array(symmetric) if traced else symmetric
    fn = jax.jit(losses.estimator_loss, static_argnums=() if traced else (7,))
    out = fn(
        g("pred_r"),
        g("pred_t"),
        g("pred_c")[:, 0],
        g("points"),
        g("model_points"),
        g("target"),
        float(parity_vectors[f"{case}_loss_w"]),
        sym,
    )
    np.testing.assert_allclose(out.loss, parity_vectors[f"{case}_loss"], atol=1e-5)
    np.testing.assert_allclose(out.distance, parity_vectors[f"{case}_loss_dis"], atol=1e-5)
    np.testing.assert_allclose(out.new_points, g("loss_new_points"), atol=1e-5)
    np.testing.assert_allclose(out.new_target, g("loss_new_target"), atol=1e-5)


@pytest.mark.parametrize("case,symmetric", CASES)
def test_refiner_loss_matches_reference(parity_vectors, case, symmetric):
    g = case_arrays(parity_vectors, case)
    out = jax.jit(losses.refiner_loss, static_argnums=(5,))(
        g("refiner_raw_r"), g("refiner_raw_t"), g("loss_new_points"), g("model_points"), g("loss_new_target"), symmetric
    )
    np.testing.assert_allclose(out.distance, parity_vectors[f"{case}_loss_refine_dis"], atol=1e-5)
    np.testing.assert_allclose(out.new_points, g("loss_refine_new_points"), atol=1e-5)
    np.testing.assert_allclose(out.new_target, g("loss_refine_new_target"), atol=1e-5)


def random_sample(rng, n=64, m=80):
    model = rng.standard_normal((m, 3)).astype(np.float32) * 0.05
    R = geometry.quaternion_to_matrix(jnp.asarray(rng.standard_normal(4), jnp.float32))
    t = jnp.array([0.05, -0.02, 0.8])
    target = geometry.transform_points(R, t, jnp.asarray(model))
    points = target[:n] + 0.002 * jnp.asarray(rng.standard_normal((n, 3)), jnp.float32)
    return dict(
        pred_r=jnp.asarray(rng.standard_normal((n, 4)), jnp.float32),
        pred_t=jnp.asarray(rng.standard_normal((n, 3)), jnp.float32) * 0.01,
        pred_c=jax.nn.sigmoid(jnp.asarray(rng.standard_normal(n), jnp.float32)),
        points=points,
        model_points=jnp.asarray(model),
        target=target,
        R_gt=R,
        t_gt=t,
    )


@pytest.mark.parametrize("symmetric", [False, True])
def test_gradients_finite_for_degenerate_inputs(symmetric):
    s = random_sample(np.random.default_rng(1))
    s["pred_r"] = s["pred_r"].at[:4].set(0.0)  # zero quaternions
    s["pred_c"] = s["pred_c"].at[4].set(0.0).at[5].set(1.0).at[6].set(1e-30)
    s["points"] = s["points"].at[7:10].set(s["points"][7])  # identical points
    s["pred_t"] = s["pred_t"].at[7:10].set(0.0)
    target = s["target"].at[:5].set(s["target"][0])

    def objective(pred_r, pred_t, pred_c):
        return losses.estimator_loss(
            pred_r, pred_t, pred_c, s["points"], s["model_points"], target, 0.015, symmetric
        ).loss

    grads = jax.jit(jax.grad(objective, argnums=(0, 1, 2)))(s["pred_r"], s["pred_t"], s["pred_c"])
    for g in grads:
        assert np.all(np.isfinite(g))
    # A prediction exactly on the target: ADD is 0 with a finite gradient.
    zero = jax.grad(lambda t: losses.add_distance(jnp.eye(3), t, s["model_points"], s["model_points"]))(jnp.zeros(3))
    assert np.all(np.isfinite(zero))


def test_batched_with_vmap_and_mixed_symmetry():
    rng = np.random.default_rng(2)
    samples = [random_sample(rng) for _ in range(4)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *samples)
    symmetric = jnp.array([True, False, True, False])
    fn = jax.jit(jax.vmap(losses.estimator_loss, in_axes=(0, 0, 0, 0, 0, 0, None, 0)))
    out = fn(
        batch["pred_r"],
        batch["pred_t"],
        batch["pred_c"],
        batch["points"],
        batch["model_points"],
        batch["target"],
        0.015,
        symmetric,
    )
    assert out.loss.shape == (4,) and out.new_points.shape == (4, 64, 3)
    for i, s in enumerate(samples):
        single = losses.estimator_loss(
            s["pred_r"],
            s["pred_t"],
            s["pred_c"],
            s["points"],
            s["model_points"],
            s["target"],
            0.015,
            bool(symmetric[i]),
        )
        np.testing.assert_allclose(out.loss[i], single.loss, rtol=1e-5)


def test_nearest_point_distance_never_exceeds_add():
    s = random_sample(np.random.default_rng(3))
    R, t = losses.hypothesis_poses(s["pred_r"], s["pred_t"], s["points"])
    mp, tg = s["model_points"][None], s["target"][None]
    add = losses.add_distance(R, t, mp, tg)
    nearest = losses.nearest_point_distance(R, t, mp, tg)
    assert add.shape == nearest.shape == (64,)
    assert np.all(np.asarray(nearest) <= np.asarray(add) + 1e-6)


def test_symmetry_aware_add_is_exact_for_symmetric_twins():
    s = random_sample(np.random.default_rng(4))
    # A 2-fold symmetry: half turn about the model's z axis.
    sym_R = jnp.stack([jnp.eye(3), jnp.diag(jnp.array([-1.0, -1.0, 1.0]))])
    sym_t = jnp.zeros((2, 3))
    targets = losses.symmetric_targets(s["R_gt"], s["t_gt"], s["model_points"], sym_R, sym_t)
    assert targets.shape == (2, 80, 3)
    twin_R, twin_t = geometry.compose_poses(s["R_gt"], s["t_gt"], sym_R[1], sym_t[1])
    twin = losses.symmetry_aware_add_distance(twin_R, twin_t, s["model_points"], targets)
    assert float(twin) < 1e-6
    assert float(losses.add_distance(twin_R, twin_t, s["model_points"], s["target"])) > 0.01
    # Batched hypotheses: equals the minimum over symmetries of ADD.
    R, t = losses.hypothesis_poses(s["pred_r"], s["pred_t"], s["points"])
    got = losses.symmetry_aware_add_distance(R, t, s["model_points"][None], targets[None])
    manual = jnp.min(
        jnp.stack([losses.add_distance(R, t, s["model_points"][None], targets[k][None]) for k in range(2)]), 0
    )
    np.testing.assert_allclose(got, manual, rtol=1e-6)
    out = losses.estimator_loss(
        s["pred_r"],
        s["pred_t"],
        s["pred_c"],
        s["points"],
        s["model_points"],
        s["target"],
        0.015,
        True,
        sym_targets=targets,
    )
    assert np.isfinite(float(out.loss))


def test_confidence_objective_and_shape_errors():
    d = jnp.array([[0.1, 0.2], [0.3, 0.4]])
    c = jnp.array([[0.5, 1.0], [0.25, 0.75]])
    expected = np.mean(np.asarray(d * c - 0.015 * np.log(c)), axis=-1)
    np.testing.assert_allclose(losses.confidence_weighted_objective(d, c, 0.015), expected, rtol=1e-6)
    s = random_sample(np.random.default_rng(5))
    with pytest.raises(ValueError, match="pred_c must have shape"):
        losses.estimator_loss(
            s["pred_r"], s["pred_t"], s["pred_c"][:, None], s["points"], s["model_points"], s["target"], 0.015, False
        )
    with pytest.raises(ValueError, match="pred_r, pred_t and points"):
        losses.hypothesis_poses(s["pred_r"][:10], s["pred_t"], s["points"])


def test_coordinate_loss_is_zero_at_the_truth_and_symmetry_aware():
    s = random_sample(np.random.default_rng(6))
    truth = losses.model_coordinates(s["R_gt"], s["t_gt"], s["points"])
    np.testing.assert_allclose(geometry.transform_points(s["R_gt"], s["t_gt"], truth), s["points"], atol=1e-5)
    assert float(losses.coordinate_loss(truth, s["points"], s["R_gt"], s["t_gt"])) < 1e-6
    # Under a 2-fold symmetry the mirrored coordinates are as right as the true ones.
    sym_R = jnp.stack([jnp.eye(3), jnp.diag(jnp.array([-1.0, -1.0, 1.0]))])
    sym_t = jnp.zeros((2, 3))
    twin = truth @ sym_R[1]
    assert float(losses.coordinate_loss(twin, s["points"], s["R_gt"], s["t_gt"])) > 0.01
    assert float(losses.coordinate_loss(twin, s["points"], s["R_gt"], s["t_gt"], sym_R, sym_t)) < 1e-6
    # Batched and jitted: equals the per-sample values; the gradient is finite at the truth.
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), (twin, s["points"], s["R_gt"], s["t_gt"]))
    got = jax.jit(losses.coordinate_loss)(*batch, jnp.stack([sym_R] * 2), jnp.stack([sym_t] * 2))
    assert got.shape == (2,) and float(got.max()) < 1e-6
    grad = jax.grad(lambda x: losses.coordinate_loss(x, s["points"], s["R_gt"], s["t_gt"]))(truth)
    assert np.all(np.isfinite(grad))
    with pytest.raises(ValueError, match="pred_x"):
        losses.coordinate_loss(truth[:10], s["points"], s["R_gt"], s["t_gt"])


def numpy_rotation(q):
    """Rotation matrix of the quaternion ``(w, x, y, z)``, normalised first (NumPy, float64)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def numpy_distance(R, t, model_points, target, symmetric):
    """ADD, or for a symmetric object each posed model point's distance to its nearest target point, averaged."""
    pred = model_points @ R.T + t
    if symmetric:
        return np.mean(cKDTree(target).query(pred)[0])  # exact nearest neighbours
    return np.mean(np.linalg.norm(pred - target, axis=1))


def numpy_estimator_loss(pred_r, pred_t, pred_c, points, model_points, target, w, symmetric):
    """DenseFusion's ``Loss`` written out hypothesis by hypothesis: ``(loss, distance, new_points, new_target)``."""
    args = [np.asarray(a, np.float64) for a in (pred_r, pred_t, pred_c, points, model_points, target)]
    pred_r, pred_t, pred_c, points, model_points, target = args
    poses = [(numpy_rotation(q), p + dt) for q, p, dt in zip(pred_r, points, pred_t, strict=True)]
    distances = np.array([numpy_distance(R, t, model_points, target, symmetric) for R, t in poses])
    loss = np.mean(distances * pred_c - w * np.log(pred_c))
    best = int(np.argmax(pred_c))
    R, t = poses[best]
    return loss, distances[best], (points - t) @ R, (target - t) @ R


@pytest.mark.parametrize("symmetric", [False, True])
def test_estimator_loss_matches_numpy(symmetric):
    s = random_sample(np.random.default_rng(7 + symmetric))
    out = jax.jit(losses.estimator_loss, static_argnums=7)(
        s["pred_r"], s["pred_t"], s["pred_c"], s["points"], s["model_points"], s["target"], 0.015, symmetric
    )
    loss, distance, new_points, new_target = numpy_estimator_loss(
        s["pred_r"], s["pred_t"], s["pred_c"], s["points"], s["model_points"], s["target"], 0.015, symmetric
    )
    np.testing.assert_allclose(out.loss, loss, rtol=2e-5)
    np.testing.assert_allclose(out.distance, distance, rtol=2e-5)
    np.testing.assert_allclose(out.new_points, new_points, atol=2e-6)
    np.testing.assert_allclose(out.new_target, new_target, atol=2e-6)


@pytest.mark.parametrize("case,symmetric", CASES)
def test_numpy_losses_match_reference(parity_vectors, case, symmetric):
    """The written-out losses agree with the reference too, so the two checks test the same thing."""
    g = lambda key: parity_vectors[f"{case}_{key}"]
    w = float(g("loss_w"))
    loss, distance, _, _ = numpy_estimator_loss(
        g("pred_r"), g("pred_t"), g("pred_c")[:, 0], g("points"), g("model_points"), g("target"), w, symmetric
    )
    np.testing.assert_allclose([loss, distance], [g("loss"), g("loss_dis")], atol=1e-5)
    R = numpy_rotation(g("refiner_raw_r"))
    np.testing.assert_allclose(
        numpy_distance(R, g("refiner_raw_t"), g("model_points"), g("loss_new_target"), symmetric),
        g("loss_refine_dis"),
        atol=1e-5,
    )


@pytest.mark.parametrize("symmetric", [False, True])
def test_refiner_loss_matches_numpy(symmetric):
    s = random_sample(np.random.default_rng(9 + symmetric))
    q, t = s["pred_r"][0], s["pred_t"][0]
    out = jax.jit(losses.refiner_loss, static_argnums=5)(q, t, s["points"], s["model_points"], s["target"], symmetric)
    R = numpy_rotation(q)
    points, target, model = (np.asarray(s[k], np.float64) for k in ("points", "target", "model_points"))
    np.testing.assert_allclose(out.distance, numpy_distance(R, np.asarray(t), model, target, symmetric), rtol=2e-5)
    np.testing.assert_allclose(out.new_points, (points - np.asarray(t)) @ R, atol=2e-6)
    np.testing.assert_allclose(out.new_target, (target - np.asarray(t)) @ R, atol=2e-6)
    # Traced symmetry flag: the same values.
    traced = jax.jit(losses.refiner_loss)(q, t, s["points"], s["model_points"], s["target"], jnp.array(symmetric))
    np.testing.assert_allclose(traced.distance, out.distance, rtol=1e-6)


def test_symmetry_aware_add_and_coordinate_loss_match_numpy():
    s = random_sample(np.random.default_rng(11))
    angles = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    sym_R = np.stack([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in angles])
    sym_t = np.tile([0.0, 0.0, 0.004], (5, 1)) * (np.arange(5)[:, None] > 0)
    R_gt, t_gt, model = (np.asarray(s[k], np.float64) for k in ("R_gt", "t_gt", "model_points"))
    targets = losses.symmetric_targets(s["R_gt"], s["t_gt"], s["model_points"], jnp.asarray(sym_R, jnp.float32),
                                       jnp.asarray(sym_t, jnp.float32))  # fmt: skip
    R, t = losses.hypothesis_poses(s["pred_r"], s["pred_t"], s["points"])
    got = losses.symmetry_aware_add_distance(R, t, s["model_points"][None], targets[None])
    want = []
    for q, p, dt in zip(np.asarray(s["pred_r"]), np.asarray(s["points"]), np.asarray(s["pred_t"]), strict=True):
        Ri, ti = numpy_rotation(q), p + dt
        per_symmetry = [numpy_distance(Ri, ti, model, model @ (R_gt @ S).T + R_gt @ st + t_gt, False)
                        for S, st in zip(sym_R, sym_t, strict=True)]  # fmt: skip
        want.append(min(per_symmetry))
    np.testing.assert_allclose(got, want, rtol=2e-5)
    pred_x = np.asarray(s["points"]) * 0.5
    points = np.asarray(s["points"], np.float64)
    # Coordinates under the equivalent pose (R_gt S, R_gt s + t_gt).
    per_symmetry = [np.mean(np.linalg.norm(pred_x - (points - (R_gt @ st + t_gt)) @ (R_gt @ S), axis=1))
                    for S, st in zip(sym_R, sym_t, strict=True)]  # fmt: skip
    np.testing.assert_allclose(
        losses.coordinate_loss(
            jnp.asarray(pred_x),
            s["points"],
            s["R_gt"],
            s["t_gt"],
            jnp.asarray(sym_R, jnp.float32),
            jnp.asarray(sym_t, jnp.float32),
        ),  # fmt: skip
        min(per_symmetry),
        rtol=2e-5,
    )


def test_symmetry_aware_add_broadcasts_targets_over_one_pose_and_breaks_ties_by_the_first():
    s = random_sample(np.random.default_rng(12))
    sym_R = jnp.stack([jnp.eye(3), jnp.diag(jnp.array([-1.0, -1.0, 1.0]))])
    targets = losses.symmetric_targets(s["R_gt"], s["t_gt"], s["model_points"], sym_R, jnp.zeros((2, 3)))
    # One pose against a batch of two target sets (the second moved 1 cm): a distance per set.
    moved = jnp.stack([targets, targets + jnp.array([0.01, 0.0, 0.0])])
    got = jax.jit(losses.symmetry_aware_add_distance)(s["R_gt"], s["t_gt"], s["model_points"], moved)
    assert got.shape == (2,)
    np.testing.assert_allclose(got, [0.0, 0.01], atol=1e-6)
    # Two symmetries at the same distance (the point halfway between its targets): the first one's gradient.
    point, ties = jnp.zeros((1, 3)), jnp.array([[[0.01, 0.0, 0.0]], [[-0.01, 0.0, 0.0]]])
    grad = jax.grad(lambda t: losses.symmetry_aware_add_distance(jnp.eye(3), t, point, ties))(jnp.zeros(3))
    np.testing.assert_allclose(grad, [-1.0, 0.0, 0.0], atol=1e-6)


def test_coordinate_loss_without_symmetries_is_per_sample():
    s = random_sample(np.random.default_rng(13))
    truth = losses.model_coordinates(s["R_gt"], s["t_gt"], s["points"])
    pred = jnp.stack([truth, truth + jnp.array([0.0, 0.02, 0.0])])
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), (s["points"], s["R_gt"], s["t_gt"]))
    got = jax.jit(losses.coordinate_loss)(pred, *batch)
    assert got.shape == (2,)
    np.testing.assert_allclose(got, [0.0, 0.02], atol=1e-6)


def test_refiner_loss_of_a_symmetric_object_uses_the_given_symmetries():
    s = random_sample(np.random.default_rng(14))
    sym_R = jnp.stack([jnp.eye(3), jnp.diag(jnp.array([-1.0, -1.0, 1.0]))])
    targets = losses.symmetric_targets(jnp.eye(3), jnp.zeros(3), s["model_points"], sym_R, jnp.zeros((2, 3)))
    # A residual pose of a half turn about z: the symmetric twin (distance 0 with the symmetries).
    half_turn = jnp.array([0.0, 0.0, 0.0, 1.0])
    twin = losses.refiner_loss(half_turn, jnp.zeros(3), s["points"], s["model_points"], s["model_points"], True,
                               targets)  # fmt: skip
    assert float(twin.distance) < 1e-6
    nearest = losses.refiner_loss(half_turn, jnp.zeros(3), s["points"], s["model_points"], s["model_points"], True)
    plain = losses.refiner_loss(half_turn, jnp.zeros(3), s["points"], s["model_points"], s["model_points"], False)
    assert float(plain.distance) > 0.01 and float(nearest.distance) > 1e-4  # the sampled points are not symmetric


def test_estimator_loss_with_symmetries_is_the_objective_of_the_symmetry_aware_distances():
    s = random_sample(np.random.default_rng(15))
    sym_R = jnp.stack([jnp.eye(3), jnp.diag(jnp.array([-1.0, -1.0, 1.0]))])
    targets = losses.symmetric_targets(s["R_gt"], s["t_gt"], s["model_points"], sym_R, jnp.zeros((2, 3)))
    out = jax.jit(losses.estimator_loss, static_argnums=7)(
        s["pred_r"], s["pred_t"], s["pred_c"], s["points"], s["model_points"], s["target"], 0.015, True, targets
    )
    R, t = losses.hypothesis_poses(s["pred_r"], s["pred_t"], s["points"])
    distances = losses.symmetry_aware_add_distance(R, t, s["model_points"][None], targets[None])
    np.testing.assert_allclose(out.loss, losses.confidence_weighted_objective(distances, s["pred_c"], 0.015),
                               rtol=1e-6)  # fmt: skip
    best = int(np.argmax(s["pred_c"]))
    np.testing.assert_allclose(out.distance, distances[best], rtol=1e-6)
    nearest = losses.estimator_loss(
        s["pred_r"], s["pred_t"], s["pred_c"], s["points"], s["model_points"], s["target"], 0.015, True
    )
    assert abs(float(nearest.loss) - float(out.loss)) > 1e-4  # not the nearest-point distance
    # The reported pose is the most confident hypothesis, without gradient.
    np.testing.assert_allclose(out.rotation, R[best], atol=1e-6)
    np.testing.assert_allclose(out.translation, t[best], atol=1e-7)
    grads = jax.grad(lambda r: jnp.sum(losses.estimator_loss(r, s["pred_t"], s["pred_c"], s["points"],
                     s["model_points"], s["target"], 0.015, False).rotation))(s["pred_r"])  # fmt: skip
    np.testing.assert_array_equal(grads, 0.0)
    with pytest.raises(ValueError, match=r"pred_c must have shape \(64,\), got \(64, 1\)"):
        losses.estimator_loss(s["pred_r"], s["pred_t"], s["pred_c"][:, None], s["points"], s["model_points"],
                              s["target"], 0.015, False)  # fmt: skip


def test_hypothesis_poses_of_a_batch_and_its_shape_checks():
    a, b = random_sample(np.random.default_rng(16)), random_sample(np.random.default_rng(17))
    stacked = {k: jnp.stack([a[k], b[k]]) for k in ("pred_r", "pred_t", "points")}
    R, t = jax.jit(losses.hypothesis_poses)(stacked["pred_r"], stacked["pred_t"], stacked["points"])
    assert R.shape == (2, 64, 3, 3) and t.shape == (2, 64, 3)
    R_b, t_b = losses.hypothesis_poses(b["pred_r"], b["pred_t"], b["points"])
    np.testing.assert_allclose(R[1], R_b, atol=1e-6)
    np.testing.assert_allclose(t[1], t_b, atol=1e-7)
    with pytest.raises(ValueError, match="pred_r, pred_t and points"):
        losses.hypothesis_poses(stacked["pred_r"][:1], stacked["pred_t"], stacked["points"])
    with pytest.raises(ValueError, match="pred_r, pred_t and points"):
        losses.hypothesis_poses(stacked["pred_r"][..., :3], stacked["pred_t"], stacked["points"])
    with pytest.raises(ValueError, match="pred_r, pred_t and points"):
        losses.hypothesis_poses(stacked["pred_r"], stacked["pred_t"][:, :10], stacked["points"][:, :10])


def test_symmetry_aware_add_keeps_float32_with_float64_enabled():
    s = random_sample(np.random.default_rng(18))
    targets = losses.symmetric_targets(s["R_gt"], s["t_gt"], s["model_points"], jnp.eye(3)[None], jnp.zeros((1, 3)))
    with jax.enable_x64(True):
        d = losses.symmetry_aware_add_distance(s["R_gt"], s["t_gt"], s["model_points"], targets)
        assert d.dtype == jnp.float32 and float(d) < 1e-6
