import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ctxpose_jax.evaluation import metrics
from ctxpose_jax.lib3d import geometry, icp


def make_cases(n, rng):
    mesh = trimesh.util.concatenate(
        [
            trimesh.creation.box((0.12, 0.06, 0.04)),
            trimesh.creation.box((0.03, 0.06, 0.08)).apply_translation((0.045, 0, 0.06)),
        ]
    )
    pts, faces = trimesh.sample.sample_surface(mesh, 3000, seed=0)
    normals = mesh.face_normals[faces]
    model = jnp.asarray(pts[:400], jnp.float32)
    R = np.asarray(geometry.quaternion_to_matrix(jnp.asarray(rng.standard_normal((n, 4)), jnp.float32)))
    t = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.5, 1.2, n)], -1)
    clouds = []
    for k in range(n):
        cam = pts @ R[k].T + t[k]
        visible = cam[np.einsum("ij,ij->i", normals @ R[k].T, cam) < 0]  # camera-facing surface only
        clouds.append(visible[rng.choice(len(visible), 300)] + rng.normal(0, 0.001, (300, 3)))
    dR = np.asarray(
        geometry.axis_angle_to_matrix(
            jnp.asarray(rng.standard_normal((n, 3)), jnp.float32), jnp.full(n, np.radians(15.0), jnp.float32)
        )
    )
    shift = rng.standard_normal((n, 3))
    t0 = t + 0.02 * shift / np.linalg.norm(shift, axis=-1, keepdims=True)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return model, f32(R), f32(t), f32(np.stack(clouds)), f32(dR @ R), f32(t0)


@pytest.mark.parametrize(
    "name, fit_one, steps",
    [
        ("gradient", lambda R0, t0, cloud, model: icp.fit_pose_to_cloud(R0, t0, cloud, model, 150), 150),
        ("icp", lambda R0, t0, cloud, model: icp.icp(R0, t0, cloud, model, 30), 30),
    ],
)
def test_fits_recover_a_perturbed_pose_batched_under_jit(name, fit_one, steps):
    model, R, t, clouds, R0, t0 = make_cases(4, np.random.default_rng(0 if name == "gradient" else 1))
    out = jax.jit(jax.vmap(lambda a, b, c: fit_one(a, b, c, model)))(R0, t0, clouds)
    assert out.rotation.shape == (4, 3, 3) and out.translation.shape == (4, 3) and out.losses.shape == (4, steps)
    before = metrics.add(R0, t0, R, t, model)
    after = metrics.add(out.rotation, out.translation, R, t, model)
    assert np.all(np.asarray(after) < 0.004), after
    assert np.all(np.asarray(after) < 0.25 * np.asarray(before))
    assert np.all(np.asarray(out.losses[:, -1]) < np.asarray(out.losses[:, 0]))
    np.testing.assert_allclose(
        out.rotation @ jnp.swapaxes(out.rotation, -1, -2), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5
    )


def test_icp_leaves_out_pairs_beyond_the_inlier_distance():
    model, R, t, clouds, R0, t0 = make_cases(1, np.random.default_rng(2))
    # Outliers 10 cm behind the object pull an untrimmed fit away; a 2 cm trim ignores them.
    cloud = jnp.concatenate([clouds[0], clouds[0][:60] + jnp.array([0.0, 0.0, 0.1])])
    trimmed = jax.jit(lambda a, b: icp.icp(a, b, cloud, model, 30, inlier_distance=0.02))(R0[0], t0[0])
    untrimmed = jax.jit(lambda a, b: icp.icp(a, b, cloud, model, 30))(R0[0], t0[0])
    err = lambda fit: float(metrics.add(fit.rotation, fit.translation, R[0], t[0], model))
    assert err(trimmed) < 0.004 < err(untrimmed)


def test_icp_rejects_batched_inputs_with_a_clear_error():
    model, R, t, clouds, R0, t0 = make_cases(2, np.random.default_rng(3))
    with pytest.raises(ValueError, match="R0 must be"):
        icp.icp(R0, t0, clouds, model)
    with pytest.raises(ValueError, match="cloud must be"):
        icp.icp(R0[0], t0[0], clouds, model)
    with pytest.raises(ValueError, match="model_points must be"):
        icp.icp(R0[0], t0[0], clouds[0], model[:, :2])


def every_iteration_icp(R0, t0, cloud, model, iterations, inlier_distance=None):
    """Point-to-point ICP that runs all its iterations: what the early stop must reproduce."""

    def step(pose, _):
        posed = geometry.transform_points(*pose, model)
        nearest = geometry.nearest_neighbor_indices(cloud, posed)
        distance = geometry.safe_norm(posed[nearest] - cloud)
        keep = jnp.ones_like(distance) if inlier_distance is None else (distance < inlier_distance).astype(cloud.dtype)
        return geometry.fit_rigid_transform(model[nearest], cloud, keep), jnp.mean(distance)

    (R, t), losses = jax.lax.scan(step, (R0, t0), None, length=iterations)
    return R, t, losses


@pytest.mark.parametrize("inlier_distance", [None, 0.01])
def test_icp_stopped_at_its_fixed_point_returns_what_every_iteration_would(inlier_distance):
    model, R, t, clouds, R0, t0 = make_cases(4, np.random.default_rng(5))
    run = lambda fit: jax.jit(jax.vmap(lambda a, b, c: fit(a, b, c, model, 80, inlier_distance=inlier_distance)))
    got = run(icp.icp)(R0, t0, clouds)
    R_all, t_all, losses_all = run(every_iteration_icp)(R0, t0, clouds)
    # The same operations on the same pairs; the two loops may be compiled with different
    # fusions, so float32 rounding (about 1e-7 of a metre-sized pose) may differ, not more.
    np.testing.assert_allclose(got.rotation, R_all, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got.translation, t_all, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got.losses, losses_all, rtol=1e-4)
    # The cases converge well before 80 iterations: the last ones repeat the fixed point.
    assert np.all(np.asarray(losses_all[:, -10:]) == np.asarray(losses_all[:, -1:]))


@pytest.mark.parametrize("inlier_distance", [None, 0.01])
def test_icp_each_returns_what_icp_returns_per_element(inlier_distance):
    model, R, t, clouds, R0, t0 = make_cases(3, np.random.default_rng(6))
    # The second element starts at its answer's fixed point; the others move: each must stop on its own.
    R0, t0 = R0.at[1].set(R[1]), t0.at[1].set(t[1])
    models = jnp.stack([model, model[::-1], model])  # every element its own model points
    got = jax.jit(lambda a, b, c, m: icp.icp_each(a, b, c, m, 40, inlier_distance))(R0, t0, clouds, models)
    assert got.rotation.shape == (3, 3, 3) and got.translation.shape == (3, 3) and got.losses.shape == (3, 40)
    for k in range(3):
        one = jax.jit(lambda a, b, c, m: icp.icp(a, b, c, m, 40, inlier_distance))(R0[k], t0[k], clouds[k], models[k])
        # One computation per element against a loop over elements: float32 rounding of a metre-sized pose.
        np.testing.assert_allclose(got.rotation[k], one.rotation, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.translation[k], one.translation, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.losses[k], one.losses, rtol=1e-4, atol=1e-9)
    after = metrics.add(got.rotation, got.translation, R, t, model)
    assert np.all(np.asarray(after) < 0.004), after


def test_icp_each_rejects_unbatched_or_mismatched_inputs():
    model, R, t, clouds, R0, t0 = make_cases(2, np.random.default_rng(7))
    models = jnp.stack([model, model])
    with pytest.raises(ValueError, match=r"R0 must be \(B, 3, 3\)"):
        icp.icp_each(R0[0], t0, clouds, models)
    with pytest.raises(ValueError, match=r"t0 must be \(B, 3\)"):
        icp.icp_each(R0, t0[:, :2], clouds, models)
    with pytest.raises(ValueError, match=r"cloud must be \(B=2, points, 3\)"):
        icp.icp_each(R0, t0, clouds[0], models)
    with pytest.raises(ValueError, match=r"model_points must be \(B=2, points, 3\)"):
        icp.icp_each(R0, t0, clouds, models[:1])


def test_fits_default_lengths_message_names_and_precision():
    model, R, t, clouds, R0, t0 = make_cases(2, np.random.default_rng(8))
    assert icp.icp(R0[0], t0[0], clouds[0], model).losses.shape == (30,)
    assert icp.icp_each(R0, t0, clouds, jnp.stack([model, model])).losses.shape == (2, 30)
    assert icp.fit_pose_to_cloud(R0[0], t0[0], clouds[0], model).losses.shape == (150,)
    with pytest.raises(ValueError, match=r"t0 must be \(3,\)"):
        icp.icp(R0[0], t0[0, :2], clouds[0], model)
    # float32 inputs give float32 poses with float64 enabled too (the optimiser's parameters follow the cloud).
    with jax.enable_x64(True):
        fit = icp.fit_pose_to_cloud(R0[0], t0[0], clouds[0], model, 3)
        assert fit.rotation.dtype == fit.translation.dtype == fit.losses.dtype == jnp.float32
        fit = icp.icp(R0[0], t0[0], clouds[0], model, 3)
        assert fit.rotation.dtype == fit.translation.dtype == fit.losses.dtype == jnp.float32


def test_icp_runs_exactly_its_iterations_when_it_does_not_converge_and_each_checks_batching():
    model, R, t, clouds, R0, t0 = make_cases(2, np.random.default_rng(9))
    for iterations in (1, 2):
        got = jax.jit(lambda a, b, c, n=iterations: icp.icp(a, b, c, model, n))(R0[0], t0[0], clouds[0])
        R_all, t_all, losses = jax.jit(lambda a, b, c, n=iterations: every_iteration_icp(a, b, c, model, n))(
            R0[0], t0[0], clouds[0]
        )
        assert not np.allclose(got.rotation, R0[0], atol=1e-4)  # it moved: the early stop did not end it
        np.testing.assert_allclose(got.rotation, R_all, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.translation, t_all, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.losses, losses, rtol=1e-4)
    models = jnp.stack([model, model])
    with pytest.raises(ValueError, match=r"cloud must be \(B=2, points, 3\)"):
        icp.icp_each(R0, t0, clouds[:, 0], models)  # (B, 3): one point per element, not batched clouds
