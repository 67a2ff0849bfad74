import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax.lib3d import geometry


def random_quaternions(n, seed=0):
    return np.random.default_rng(seed).standard_normal((n, 4)).astype(np.float32)


def test_quaternion_matrix_round_trip_batched_and_jitted():
    q = random_quaternions(64).reshape(8, 8, 4)
    R = jax.jit(geometry.quaternion_to_matrix)(q)
    assert R.shape == (8, 8, 3, 3)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ jnp.swapaxes(R, -1, -2), eye, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.det(R), 1.0, atol=1e-5)
    q_back = jax.jit(geometry.matrix_to_quaternion)(R)
    q_unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q_unit = np.where(q_unit[..., :1] < 0, -q_unit, q_unit)
    np.testing.assert_allclose(q_back, q_unit, atol=1e-5)


def test_matrix_to_quaternion_handles_half_turns():
    # Half turns about each axis and a diagonal: the branches with w ~ 0.
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]):
        R = geometry.axis_angle_to_matrix(jnp.array(axis, jnp.float32), jnp.pi)
        q = geometry.matrix_to_quaternion(R)
        np.testing.assert_allclose(geometry.quaternion_to_matrix(q), R, atol=1e-6)


def test_quaternion_convention_is_scalar_first():
    # A rotation of 90 degrees about z maps x to y.
    q = jnp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(geometry.quaternion_to_matrix(q) @ jnp.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)


@pytest.mark.parametrize("q", [np.zeros(4), np.array([1e-20, 0, 0, 0]), np.array([0, 1e-9, -1e-9, 0])])
def test_quaternion_gradient_finite_near_zero(q):
    f = lambda q: jnp.sum(geometry.quaternion_to_matrix(q) @ jnp.array([0.3, -0.2, 0.5]))
    g = jax.grad(f)(jnp.asarray(q, jnp.float32))
    assert np.all(np.isfinite(g))
    assert np.all(np.isfinite(geometry.quaternion_to_matrix(jnp.asarray(q, jnp.float32))))


def test_zero_quaternion_is_identity():
    np.testing.assert_allclose(geometry.quaternion_to_matrix(jnp.zeros(4)), np.eye(3))


def test_compose_and_invert():
    R = geometry.quaternion_to_matrix(random_quaternions(5))
    t = jnp.arange(15.0).reshape(5, 3)
    Ri, ti = geometry.invert_pose(R, t)
    R0, t0 = geometry.compose_poses(R, t, Ri, ti)
    np.testing.assert_allclose(R0, np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(t0, 0.0, atol=1e-4)
    pts = jnp.ones((5, 7, 3))
    Rc, tc = geometry.compose_poses(R, t, Ri, ti + 1.0)
    np.testing.assert_allclose(
        geometry.transform_points(Rc, tc, pts),
        geometry.transform_points(R, t, geometry.transform_points(Ri, ti + 1.0, pts)),
        atol=1e-4,
    )


def test_transform_points_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="R must have shape"):
        geometry.transform_points(jnp.eye(4), jnp.zeros(3), jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="points must have shape"):
        geometry.transform_points(jnp.eye(3), jnp.zeros(3), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match="q must have shape"):
        geometry.quaternion_to_matrix(jnp.zeros(3))


K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]], np.float32)


def test_backproject_follows_densefusion_and_inverts_projection():
    rows = jnp.array([0, 100, 479])
    cols = jnp.array([0, 325, 639])
    z = jnp.array([0.5, 1.0, 1.5])
    pts = jax.jit(geometry.backproject)(z, rows, cols, K)
    expected_x = (np.array([0, 325, 639]) - K[0, 2]) * np.array([0.5, 1.0, 1.5]) / K[0, 0]
    np.testing.assert_allclose(pts[:, 0], expected_x, rtol=1e-6)
    np.testing.assert_allclose(pts[:, 2], z)
    uv = geometry.project_points(pts, K)
    np.testing.assert_allclose(uv, np.stack([cols, rows], -1), atol=1e-3)


def test_depth_to_points_of_a_crop():
    depth = jnp.full((2, 4, 5), 0.8)
    pts = geometry.depth_to_points(depth, K, origin=(10, 20))
    assert pts.shape == (2, 4, 5, 3)
    ref = geometry.backproject(jnp.array([0.8]), jnp.array([13]), jnp.array([24]), K)[0]
    np.testing.assert_allclose(pts[1, 3, 4], ref, rtol=1e-6)


def brute_force_nearest(query, ref):
    d = np.linalg.norm(query[..., :, None, :] - ref[..., None, :, :], axis=-1)
    return d.argmin(-1), d.min(-1)


@pytest.mark.parametrize("n_ref", [1, 7, 500, 5000])
def test_nearest_neighbors_match_brute_force(n_ref):
    rng = np.random.default_rng(n_ref)
    # Far from the origin, as camera-frame points are: the search must centre them.
    query = (rng.standard_normal((3, 50, 3)) * 0.05 + [0.1, -0.2, 1.2]).astype(np.float32)
    ref = (rng.standard_normal((3, n_ref, 3)) * 0.05 + [0.1, -0.2, 1.2]).astype(np.float32)
    idx = jax.jit(geometry.nearest_neighbor_indices)(query, ref)
    dist = geometry.nearest_neighbor_distances(query, ref)
    ref_idx, ref_dist = brute_force_nearest(query.astype(np.float64), ref.astype(np.float64))
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-6)
    assert np.mean(np.asarray(idx) == ref_idx) > 0.98


def test_nearest_neighbors_broadcast_and_gradient():
    rng = np.random.default_rng(0)
    query = jnp.asarray(rng.standard_normal((4, 20, 3)), jnp.float32)
    ref = jnp.asarray(rng.standard_normal((30, 3)), jnp.float32)
    assert geometry.nearest_neighbor_indices(query, ref).shape == (4, 20)
    # Identical points: zero distance with a finite gradient.
    g = jax.grad(lambda q: geometry.nearest_neighbor_distances(q, ref).sum())(ref[:5])
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(geometry.nearest_neighbor_distances(ref[:5], ref), 0.0, atol=1e-6)


@pytest.mark.parametrize("batched", ["both", "query", "ref", "nested", "ref with more axes"])
def test_nearest_neighbors_under_vmap_are_the_batched_search(batched):
    # vmap hands the search the whole batch (its own rule), which must give what the
    # broadcasting call gives, for either set batched, nested vmaps, and gradients through it.
    rng = np.random.default_rng(7)
    q = jnp.asarray(rng.standard_normal((4, 3, 20, 3)), jnp.float32)
    r = jnp.asarray(rng.standard_normal((4, 3, 30, 3)), jnp.float32)
    nn = geometry.nearest_neighbor_indices
    if batched == "both":
        got, expected = jax.jit(jax.vmap(nn))(q[:, 0], r[:, 0]), nn(q[:, 0], r[:, 0])
    elif batched == "query":
        got, expected = jax.vmap(nn, in_axes=(0, None))(q[:, 0], r[0, 0]), nn(q[:, 0], r[0, 0])
    elif batched == "ref":
        got = jax.vmap(nn, in_axes=(None, 0))(q[0, 0], r[:, 0])
        expected = nn(jnp.broadcast_to(q[0, 0], (4, 20, 3)), r[:, 0])
    elif batched == "nested":
        got, expected = jax.vmap(jax.vmap(nn))(q, r), nn(q, r)
    else:
        got = jax.vmap(nn, in_axes=(None, 0))(q[0, 0], r)
        expected = nn(jnp.broadcast_to(q[0, 0], (4, 3, 20, 3)), r)
    np.testing.assert_array_equal(got, expected)
    brute, _ = brute_force_nearest(np.asarray(q, np.float64), np.asarray(r, np.float64))
    if batched == "nested":
        assert np.mean(np.asarray(got) == brute) > 0.98
    loss = lambda q, r: geometry.nearest_neighbor_distances(q, r).sum()
    grads = jax.vmap(jax.grad(loss, argnums=(0, 1)))(q[:, 0], r[:, 0])
    expected_grads = jax.grad(loss, argnums=(0, 1))(q[:, 0], r[:, 0])
    for a, b in zip(grads, expected_grads, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_fit_rigid_transform_recovers_poses_batched_and_jitted():
    rng = np.random.default_rng(3)
    R = geometry.quaternion_to_matrix(random_quaternions(6, seed=3)).reshape(2, 3, 3, 3)
    t = rng.standard_normal((2, 3, 3)).astype(np.float32)
    source = (rng.standard_normal((2, 3, 50, 3)) * 0.05).astype(np.float32)
    target = geometry.transform_points(R, t, source)
    R_fit, t_fit = jax.jit(geometry.fit_rigid_transform)(source, target)
    np.testing.assert_allclose(R_fit, R, atol=1e-4)
    np.testing.assert_allclose(t_fit, t, atol=1e-4)
    np.testing.assert_allclose(jnp.linalg.det(R_fit), 1.0, atol=1e-5)


def test_fit_rigid_transform_weights_ignore_outliers_and_never_reflect():
    rng = np.random.default_rng(4)
    source = (rng.standard_normal((40, 3)) * 0.05).astype(np.float32)
    R = geometry.axis_angle_to_matrix(jnp.array([0.0, 0.6, 0.8]), 1.0)
    target = np.array(geometry.transform_points(R, jnp.array([0.1, 0.0, 0.9]), source))
    target[:10] += rng.standard_normal((10, 3)).astype(np.float32)  # gross outliers
    weights = np.r_[np.zeros(10), np.ones(30)].astype(np.float32)
    R_fit, t_fit = geometry.fit_rigid_transform(source, target, weights)
    np.testing.assert_allclose(R_fit, R, atol=1e-4)
    np.testing.assert_allclose(t_fit, [0.1, 0.0, 0.9], atol=1e-4)
    # A mirrored target is matched by the best proper rotation, not by a reflection.
    R_m, _ = geometry.fit_rigid_transform(source, source * np.array([-1.0, 1.0, 1.0], np.float32))
    np.testing.assert_allclose(jnp.linalg.det(R_m), 1.0, atol=1e-5)
    # All-zero weights fall back to equal weights.
    R0, t0 = geometry.fit_rigid_transform(source, target, np.zeros(40, np.float32))
    assert np.all(np.isfinite(R0)) and np.all(np.isfinite(t0))


def test_fit_rigid_transform_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="same number of points"):
        geometry.fit_rigid_transform(jnp.zeros((5, 3)), jnp.zeros((6, 3)))
    with pytest.raises(ValueError, match="weights"):
        geometry.fit_rigid_transform(jnp.zeros((5, 3)), jnp.zeros((5, 3)), jnp.ones(4))
    with pytest.raises(ValueError, match=r"^source must have shape \(\.\.\., 3\), got \(5, 2\)$"):
        geometry.fit_rigid_transform(jnp.zeros((5, 2)), jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"^target must have shape \(\.\.\., 3\), got \(5, 4\)$"):
        geometry.fit_rigid_transform(jnp.zeros((5, 3)), jnp.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"weights must be \(\.\.\., 5\), got \(4,\)"):
        geometry.fit_rigid_transform(jnp.zeros((5, 3)), jnp.zeros((5, 3)), jnp.ones(4))


def test_depth_to_points_of_every_pixel_of_an_unbatched_crop_and_its_shape_message():
    depth = jnp.asarray(np.random.default_rng(2).uniform(0.5, 1.5, (3, 5)), jnp.float32)
    pts = jax.jit(geometry.depth_to_points, static_argnums=2)(depth, K, (7, 30))
    assert pts.shape == (3, 5, 3)
    rows, cols = np.mgrid[7:10, 30:35]
    expected = geometry.backproject(depth.reshape(-1), jnp.asarray(rows.reshape(-1)), jnp.asarray(cols.reshape(-1)), K)
    np.testing.assert_allclose(pts.reshape(-1, 3), expected, rtol=1e-6)
    with pytest.raises(ValueError, match=r"depth must have shape \(\.\.\., H, W\), got \(5,\)"):
        geometry.depth_to_points(depth[0], K)


def test_project_points_batched_with_a_camera_each_and_its_shape_message():
    rng = np.random.default_rng(3)
    pts = jnp.asarray(rng.uniform(-0.2, 0.2, (2, 4, 3)) + [0, 0, 1.0], jnp.float32)
    Ks = jnp.stack([jnp.asarray(K), jnp.asarray(K).at[0, 2].add(10.0)])
    uv = jax.jit(geometry.project_points)(pts, Ks)
    assert uv.shape == (2, 4, 2)
    for b in range(2):
        x, y, z = np.asarray(pts[b]).T
        Kb = np.asarray(Ks[b])
        np.testing.assert_allclose(uv[b], np.stack([Kb[0, 0] * x / z + Kb[0, 2], Kb[1, 1] * y / z + Kb[1, 2]], -1),
                                   rtol=1e-5)  # fmt: skip
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\), got \(4, 2\)"):
        geometry.project_points(pts[0, :, :2], K)


def test_pose_functions_name_the_argument_of_a_wrong_shape():
    R, t = jnp.eye(3), jnp.zeros(3)
    with pytest.raises(ValueError, match=r"^R must have shape \(\.\.\., 3, 3\), got \(3, 4\)$"):
        geometry.matrix_to_quaternion(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"^R1 must have shape \(\.\.\., 3, 3\), got \(3,\)$"):
        geometry.compose_poses(t, t, R, t)
    with pytest.raises(ValueError, match=r"^R2 must have shape \(\.\.\., 3, 3\), got \(4, 4\)$"):
        geometry.compose_poses(R, t, jnp.eye(4), t)
    with pytest.raises(ValueError, match=r"^R must have shape \(\.\.\., 3, 3\), got \(2, 3\)$"):
        geometry.invert_pose(jnp.zeros((2, 3)), t)
    for bad in (jnp.zeros((3, 4)), jnp.zeros(9)):
        with pytest.raises(ValueError, match=rf"^K must have shape \(\.\.\., 3, 3\), got \({bad.shape[0]},"):
            geometry.project_points(jnp.ones((2, 3)), bad)


def test_backproject_keeps_the_depths_precision_with_float64_enabled():
    rows, cols = jnp.array([0, 5]), jnp.array([3, 9])
    with jax.enable_x64(True):
        pts = geometry.backproject(jnp.array([0.5, 1.0], jnp.float32), rows, cols, jnp.asarray(K))
        assert pts.dtype == jnp.float32
        wide = geometry.backproject(jnp.array([0.5, 1.0], jnp.float64), rows, cols, jnp.asarray(K, jnp.float64))
        assert wide.dtype == jnp.float64
    np.testing.assert_allclose(pts, wide, rtol=1e-6)
    np.testing.assert_allclose(wide[:, 1], (np.array([0, 5]) - K[1, 2]) * np.array([0.5, 1.0]) / K[1, 1], rtol=1e-6)


def test_axis_angle_is_scipys_rotation_vector_for_unnormalised_batched_axes():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    axes = rng.standard_normal((2, 3, 3)) * [[[0.1]], [[5.0]]]  # any length
    angles = rng.uniform(-np.pi, np.pi, (2, 3))
    R = jax.jit(geometry.axis_angle_to_matrix)(jnp.asarray(axes, jnp.float32), jnp.asarray(angles, jnp.float32))
    assert R.shape == (2, 3, 3, 3)
    unit = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    expected = Rotation.from_rotvec((unit * angles[..., None]).reshape(-1, 3)).as_matrix().reshape(2, 3, 3, 3)
    np.testing.assert_allclose(R, expected, atol=1e-5)
    # One angle for every axis broadcasts; float32 axes stay float32 with float64 enabled.
    np.testing.assert_allclose(geometry.axis_angle_to_matrix(jnp.asarray(axes[0], jnp.float32), 0.7),
                               Rotation.from_rotvec(unit[0] * 0.7).as_matrix(), atol=1e-5)  # fmt: skip
    with jax.enable_x64(True):
        assert geometry.axis_angle_to_matrix(jnp.ones(3, jnp.float32), np.float64(0.3)).dtype == jnp.float32
    with pytest.raises(ValueError, match=r"^axis must have shape \(\.\.\., 3\), got \(2,\)$"):
        geometry.axis_angle_to_matrix(jnp.ones(2), 0.1)


def test_rigid_fit_weights_scale_free_zero_means_equal_and_float32_stays_float32():
    rng = np.random.default_rng(5)
    source = jnp.asarray(rng.standard_normal((12, 3)), jnp.float32)
    target = jnp.asarray(rng.standard_normal((12, 3)), jnp.float32)  # no exact fit: the weights matter
    weights = jnp.asarray(rng.uniform(0.1, 1.0, 12), jnp.float32)
    fit = jax.jit(geometry.fit_rigid_transform)
    R, t = fit(source, target, weights)
    for scale in (1e-3, 0.5, 40.0):
        R_s, t_s = fit(source, target, weights * scale)
        np.testing.assert_allclose(R_s, R, atol=2e-5)
        np.testing.assert_allclose(t_s, t, atol=2e-5)
    R_1, t_1 = fit(source, target)
    R_0, t_0 = fit(source, target, jnp.zeros(12))
    np.testing.assert_allclose(R_0, R_1, atol=1e-6)
    np.testing.assert_allclose(t_0, t_1, atol=1e-6)
    assert not np.allclose(R_1, R, atol=1e-3)
    with jax.enable_x64(True):
        R_64, t_64 = geometry.fit_rigid_transform(source, target)
        assert R_64.dtype == jnp.float32 and t_64.dtype == jnp.float32
        assert geometry.quaternion_to_matrix(jnp.zeros(4, jnp.float32)).dtype == jnp.float32
    with pytest.raises(ValueError, match=r"^t must have shape \(\.\.\., 3\), got \(2,\)$"):
        geometry.transform_points(jnp.eye(3), jnp.zeros(2), jnp.zeros((4, 3)))


def test_one_axis_turned_by_several_angles_and_the_neighbour_searchs_shape_messages():
    R = geometry.axis_angle_to_matrix(jnp.array([0.0, 0.0, 2.0]), jnp.array([0.0, np.pi / 2, np.pi]))
    assert R.shape == (3, 3, 3)
    np.testing.assert_allclose(R[1], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(R[2], np.diag([-1.0, -1.0, 1.0]), atol=1e-6)
    with pytest.raises(ValueError, match=r"^query must have shape \(\.\.\., 3\), got \(4, 2\)$"):
        geometry.nearest_neighbor_indices(jnp.zeros((4, 2)), jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"^ref must have shape \(\.\.\., 3\), got \(5, 4\)$"):
        geometry.nearest_neighbor_indices(jnp.zeros((4, 3)), jnp.zeros((5, 4)))
