import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax.evaluation import metrics
from ctxpose_jax.lib3d import symmetry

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


def assert_matches_bop(v, name, cast, rtol):
    """Every case of metric ``name`` within ``rtol`` of the BOP toolkit's value (a NaN fails)."""
    for oid in np.unique(v["obj_id"]):
        sel = v["obj_id"] == oid
        got = evaluate_metric(name, {k: cast(x) for k, x in v.items()}, oid, sel)
        assert np.all(np.isfinite(got)), f"{name} of object {oid} is not finite"
        np.testing.assert_allclose(got, v[name][sel], rtol=rtol, atol=0, err_msg=f"{name}, object {oid}")


@pytest.mark.parametrize("name", METRIC_KEYS)
def test_bop_toolkit_values_float64(bop_vectors, name):
    with jax.enable_x64(True):
        assert_matches_bop(bop_vectors, name, lambda x: x, 1e-6)


@pytest.mark.parametrize("name", METRIC_KEYS)
def test_bop_toolkit_values_float32(bop_vectors, name):
    cast = lambda x: x.astype(np.float32) if x.dtype == np.float64 else x
    assert_matches_bop(bop_vectors, name, cast, 1e-4)


def brute_force(name, R_est, t_est, R_gt, t_gt, K, pts, sym_R, sym_t):
    """One case of metric ``name`` by explicit loops over points and symmetries (NumPy, float64)."""
    est = pts @ R_est.T + t_est
    gt = pts @ R_gt.T + t_gt

    def project(x):
        uvw = x @ K.T
        return uvw[:, :2] / uvw[:, 2:]

    if name == "add":
        return np.mean([np.linalg.norm(e - g) for e, g in zip(est, gt, strict=True)])
    if name == "adi":
        return np.mean([min(np.linalg.norm(e - g) for e in est) for g in gt])
    if name in ("mssd", "mspd"):
        worst = []
        for S_R, S_t in zip(sym_R, sym_t, strict=True):
            gt_sym = pts @ (R_gt @ S_R).T + (R_gt @ S_t + t_gt)
            if name == "mssd":
                worst.append(max(np.linalg.norm(e - g) for e, g in zip(est, gt_sym, strict=True)))
            else:
                pe, pg = project(est), project(gt_sym)
                worst.append(max(np.linalg.norm(a - b) for a, b in zip(pe, pg, strict=True)))
        return min(worst)
    if name == "re":
        cos = (np.trace(R_est @ R_gt.T) - 1) / 2
        return np.degrees(np.arccos(np.clip(cos, -1, 1)))
    if name == "te":
        return np.sqrt(np.sum((t_est - t_gt) ** 2))
    if name == "proj":
        return np.mean([np.linalg.norm(a - b) for a, b in zip(project(est), project(gt), strict=True)])
    raise KeyError(name)


@pytest.mark.parametrize("name", METRIC_KEYS)
def test_metrics_match_brute_force(bop_vectors, name):
    """Independent of the golden values: loops over points and symmetries, on 3 cases per object
    (a symmetric twin, a perturbation and a random rotation) and 150 model points."""
    v = bop_vectors
    with jax.enable_x64(True):
        for oid in np.unique(v["obj_id"]):
            cases = np.flatnonzero(v["obj_id"] == oid)[[0, 10, 22]]
            pts = v[f"pts_{oid}"][:: max(1, len(v[f"pts_{oid}"]) // 150)]
            # Every discrete symmetry (the eggbox's and glue's two); a continuous one's samples thinned.
            step = 1 if len(v[f"sym_R_{oid}"]) <= 16 else 8
            sym = (v[f"sym_R_{oid}"][::step], v[f"sym_t_{oid}"][::step])
            assert len(sym[0]) == len(v[f"sym_R_{oid}"]) or len(sym[0]) > 16
            sel = np.zeros(len(v["obj_id"]), bool)
            sel[cases] = True
            got = evaluate_metric(name, dict(v, **{f"pts_{oid}": pts, f"sym_R_{oid}": sym[0], f"sym_t_{oid}": sym[1]}),
                                  oid, sel)  # fmt: skip
            want = [brute_force(name, v["R_est"][i], v["t_est"][i], v["R_gt"][i], v["t_gt"][i], v["K"], pts, *sym)
                    for i in cases]  # fmt: skip
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=f"{name}, object {oid}")


def test_symmetric_twins_score_as_bop_says(bop_vectors):
    # The first 4 cases of each symmetric object are symmetric twins of the GT.
    v = bop_vectors
    sel = np.flatnonzero(v["obj_id"] == 10)[:4]
    mask = np.zeros_like(v["obj_id"], bool)
    mask[sel] = True
    assert np.all(evaluate_metric("add", v, 10, mask) > 0.1 * v["diameter_10"])
    assert np.all(evaluate_metric("adi", v, 10, mask) < 0.1 * v["diameter_10"])


def test_symmetry_transformations_match_bop(bop_vectors, lmo_models_info):
    info = lmo_models_info
    for oid in (1, 10, 11):
        R, t = symmetry.symmetry_transformations(info[str(oid)], max_sym_disc_step=0.01)
        np.testing.assert_allclose(R, bop_vectors[f"sym_R_{oid}"], atol=1e-12)
        np.testing.assert_allclose(t, bop_vectors[f"sym_t_{oid}"], atol=1e-9)
    cylinder = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    R, t = symmetry.symmetry_transformations(cylinder, 0.01)
    np.testing.assert_allclose(R, bop_vectors["sym_R_99"], atol=1e-12)
    np.testing.assert_allclose(R[0], np.eye(3))


def test_continuous_symmetry_about_any_axis_is_scipys_rotation_and_fixes_its_axis():
    """A tilted axis of any length: each sample is the rotation by its angle about the unit axis (scipy's
    rotation vector), keeps points on the axis (through ``offset``) in place, and the default step is 0.01."""
    from scipy.spatial.transform import Rotation

    axis, offset = np.array([1.0, -2.0, 2.0]), np.array([10.0, 0.0, -5.0])  # |axis| = 3
    info = {"symmetries_continuous": [{"axis": axis.tolist(), "offset": offset.tolist()}]}
    R, t = symmetry.symmetry_transformations(info, max_sym_disc_step=0.5)
    angles = 2 * np.pi * np.arange(7) / 7  # ceil(pi / 0.5) samples
    expected = Rotation.from_rotvec(angles[:, None] * (axis / 3.0)).as_matrix()
    np.testing.assert_allclose(R, expected, atol=1e-12)
    on_axis = offset + 0.7 * axis
    np.testing.assert_allclose(R @ on_axis + t, np.broadcast_to(on_axis, (7, 3)), atol=1e-9)
    default, _ = symmetry.symmetry_transformations(info)
    assert len(default) == int(np.ceil(np.pi / 0.01))
    integer_info = {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10, 0, 0, 0, 1]]}
    assert symmetry.symmetry_transformations(integer_info)[0].dtype == np.float64
    for broken in ({"axis": [0, 0, 1]}, {"offset": [0, 0, 0]}):
        with pytest.raises(ValueError, match=r"symmetries_continuous\[0\] needs 'axis' and 'offset'"):
            symmetry.symmetry_transformations({"symmetries_continuous": [broken]})


def test_symmetry_transformations_combine_and_scale():
    info = {
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 5]}],
    }
    R, t = symmetry.symmetry_transformations(info, max_sym_disc_step=0.5, unit_scale=0.001)
    assert R.shape == (2 * 7, 3, 3) and t.shape == (14, 3)
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # Every transformation maps the object's symmetry axis point (0, 0, 5) mm onto
    # the axis: rotations about z through the offset keep it fixed.
    np.testing.assert_allclose(t[:7], 0.0, atol=1e-12)
    # The discrete symmetry (a half turn about x with a 10 mm shift along z, then each
    # rotation about z): the shift survives, in metres, and the rotation is R_z @ diag(1, -1, -1).
    np.testing.assert_allclose(t[7:], np.broadcast_to([0, 0, 0.01], (7, 3)), atol=1e-12)
    np.testing.assert_allclose(R[7:], R[:7] @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    angles = np.degrees(np.arctan2(R[:7, 1, 0], R[:7, 0, 0])) % 360
    np.testing.assert_allclose(angles, np.arange(7) * 360 / 7, atol=1e-9)
    with pytest.raises(ValueError, match="symmetries_discrete\\[0\\]"):
        symmetry.symmetry_transformations({"symmetries_discrete": [[1, 0, 0]]})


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


def _vsd_brute_force(depth_est, depth_gt, depth_test, K, diameter, delta, taus):
    """VSD pixel by pixel, as the BOP toolkit's formula reads (bop19 visibility, step cost)."""
    h, w = depth_test.shape

    def distance(depth, r, c):
        x, y = (c - K[0, 2]) * depth / K[0, 0], (r - K[1, 2]) * depth / K[1, 1]
        return float(np.sqrt(x * x + y * y + depth * depth))

    errors = []
    for tau in taus:
        union = inter_far = outside = 0
        for r in range(h):
            for c in range(w):
                d_test, d_gt, d_est = (distance(float(d[r, c]), r, c) for d in (depth_test, depth_gt, depth_est))
                vis_gt = d_gt > 0 and (d_gt - d_test <= delta or d_test == 0)
                vis_est = d_est > 0 and (d_est - d_test <= delta or d_test == 0 or vis_gt)
                if vis_gt or vis_est:
                    union += 1
                    if vis_gt and vis_est:
                        inter_far += abs(d_gt - d_est) / diameter >= tau
                    else:
                        outside += 1
        errors.append(1.0 if union == 0 else (inter_far + outside) / union)
    return np.array(errors)


def test_vsd_matches_the_formula_and_hand_made_cases():
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    rng = np.random.default_rng(0)
    gt = np.zeros((12, 16))
    gt[3:9, 4:12] = 0.5 + 0.01 * rng.uniform(size=(6, 8))  # a slab of 0.08 m diameter at half a metre
    scene = np.where(gt > 0, gt, 0.9)  # the object in front of a wall
    diameter, taus = 0.08, metrics.VSD_TAUS
    # A pose moved 2.1 cm in depth: every shared pixel over a quarter diameter off (2.1 cm at the image
    # centre, more along the slanted rays; 2 cm would tie with tau = 0.25 up to float32 rounding).
    shifted = np.where(gt > 0, gt + 0.021, 0.0)
    e = np.asarray(jax.jit(metrics.vsd)(shifted, gt, scene, K, diameter))
    np.testing.assert_allclose(e, _vsd_brute_force(shifted, gt, scene, K, diameter, 0.015, taus), atol=1e-6)
    assert np.all(e[np.array(taus) <= 0.25 + 1e-9] == 1.0) and np.all(e[np.array(taus) > 0.3] == 0.0)
    # The estimate equal to the ground truth: no error at any tolerance.
    np.testing.assert_array_equal(metrics.vsd(gt, gt, scene, K, diameter), np.zeros(len(taus)))
    # Half the object hidden behind an occluder: the hidden half is in neither visible part, so a
    # pose that differs only there costs nothing ...
    occluded = scene.copy()
    occluded[3:9, 4:8] = 0.3
    wrong_behind = gt.copy()
    wrong_behind[3:9, 4:8] += 0.05
    np.testing.assert_array_equal(metrics.vsd(wrong_behind, gt, occluded, K, diameter), np.zeros(len(taus)))
    # ... and the estimate off where it is visible is charged for those pixels only.
    wrong_visible = gt.copy()
    wrong_visible[3:9, 8:12] += 0.05
    e = np.asarray(metrics.vsd(wrong_visible, gt, occluded, K, diameter))
    np.testing.assert_allclose(e, _vsd_brute_force(wrong_visible, gt, occluded, K, diameter, 0.015, taus), atol=1e-6)
    # A random case and the batched form.
    est = np.where(rng.uniform(size=gt.shape) < 0.7, gt + rng.normal(0, 0.01, gt.shape), 0.0)
    np.testing.assert_allclose(metrics.vsd(est, gt, scene, K, diameter),
                               _vsd_brute_force(est, gt, scene, K, diameter, 0.015, taus), atol=1e-6)  # fmt: skip
    batched = metrics.vsd(np.stack([est, gt]), np.stack([gt, gt]), np.stack([scene, scene]), np.stack([K, K]),
                          np.array([diameter, diameter]))  # fmt: skip
    assert batched.shape == (2, len(taus)) and np.all(batched[1] == 0)
    # Nothing rendered: error 1.
    np.testing.assert_array_equal(metrics.vsd(np.zeros_like(gt), np.zeros_like(gt), scene, K, diameter), 1.0)
    with pytest.raises(ValueError, match="depth images must be one"):
        metrics.vsd(est[:-1], gt, scene, K, diameter)


def test_distance_image_is_each_pixels_distance_from_the_camera_centre():
    # fx != fy and the principal point off-centre, so that a swapped entry of K shows.
    K = np.array([[40.0, 0, 5.5], [0, 60.0, 2.5], [0, 0, 1]])
    depth = np.random.default_rng(1).uniform(0.4, 0.9, (7, 9))
    rows, cols = np.mgrid[:7, :9]
    x, y = (cols - 5.5) * depth / 40.0, (rows - 2.5) * depth / 60.0
    with jax.enable_x64(True):
        got = metrics._distance_image(jnp.asarray(depth), jnp.asarray(K))
    np.testing.assert_allclose(got, np.sqrt(x * x + y * y + depth * depth), rtol=1e-12)


def _one_pixel(value):
    """A 3 x 3 depth image, ``value`` at its centre (the principal point of ``K_CENTRE``) and 0 elsewhere:
    there the distance is the depth itself."""
    image = np.zeros((3, 3))
    image[1, 1] = value
    return image


K_CENTRE = np.array([[10.0, 0, 1], [0, 10.0, 1], [0, 0, 1]])


def test_vsd_tolerances_are_inclusive_and_one_pixel_counts_once():
    # Depths in binary fractions: the differences are exact, so the ties are ties.
    gt, est = _one_pixel(0.5), _one_pixel(0.625)
    # Misalignment of 0.125 m = 0.25 of a 0.5 m diameter: at tau = 0.25 the pixel is off, above it not.
    e = metrics.vsd(est, gt, _one_pixel(0.5), K_CENTRE, 0.5, taus=(0.125, 0.25, 0.5))
    np.testing.assert_array_equal(e, [1.0, 1.0, 0.0])
    # One pixel, estimated right: error 0 (not the 1 of an empty union).
    np.testing.assert_array_equal(metrics.vsd(gt, gt, gt, K_CENTRE, 0.5), np.zeros(len(metrics.VSD_TAUS)))
    # The object 0.0625 m behind the measured surface is visible at delta = 0.0625, hidden above it: so
    # the estimate in front, where the ground truth is hidden, is outside the intersection.
    behind, front = _one_pixel(0.5625), _one_pixel(0.5)
    assert float(metrics.vsd(front, behind, _one_pixel(0.5), K_CENTRE, 0.5, delta=0.0625, taus=(0.5,))[0]) == 0.0
    assert float(metrics.vsd(front, behind, _one_pixel(0.5), K_CENTRE, 0.5, delta=0.05, taus=(0.5,))[0]) == 1.0
    # Where nothing was measured both renderings are visible.
    np.testing.assert_array_equal(metrics.vsd(est, gt, np.zeros((3, 3)), K_CENTRE, 0.5, taus=(0.5,)), [0.0])
    # A visible ground-truth pixel the estimate does not cover is an error at any tolerance.
    np.testing.assert_array_equal(metrics.vsd(np.zeros((3, 3)), gt, gt, K_CENTRE, 0.5, taus=(0.5, 20.0)), [1, 1])
    with pytest.raises(ValueError, match=r"K must be \(\.\.\., 3, 3\), got \(3, 4\)"):
        metrics.vsd(gt, gt, gt, K_CENTRE[:, :2].repeat(2, 1), 0.5)


def test_rotation_error_from_a_single_pose_to_batches_and_at_180_degrees():
    turn = np.array([[np.cos(0.7), -np.sin(0.7), 0], [np.sin(0.7), np.cos(0.7), 0], [0, 0, 1]])
    assert float(metrics.rotation_error(turn, np.eye(3))) == pytest.approx(np.degrees(0.7), rel=1e-5)
    batch = np.broadcast_to(turn, (2, 4, 3, 3))
    np.testing.assert_allclose(metrics.rotation_error(batch, np.eye(3)), np.full((2, 4), np.degrees(0.7)), rtol=1e-5)
    # A half turn whose matrix is a little larger than a rotation: its cosine falls under -1.
    half = np.diag([-1.0, -1.0, 1.0]) * (1 + 1e-5)
    assert float(metrics.rotation_error(half, np.eye(3))) == pytest.approx(180.0)


def test_projection_error_of_a_single_pose_and_the_pose_names_in_errors():
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    moved = float(metrics.projection_error(np.eye(3), [0.01, 0, 1], np.eye(3), [0.0, 0, 1], K, pts))
    assert moved == pytest.approx(1.0, rel=1e-5)  # 1 cm at 1 m: one pixel at f = 100
    for args, name in (((np.eye(3)[:2], [0, 0, 1], np.eye(3), [0, 0, 1]), "R_est"),
                       ((np.eye(3), [0, 0, 1], np.eye(3), [0, 1]), "t_gt")):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            metrics.projection_error(*args, K, pts)


def test_accuracy_counts_errors_strictly_below_the_threshold_and_auc_goes_to_10_cm():
    assert float(metrics.accuracy(jnp.array([0.25, 0.5, 0.75]), 0.5)) == pytest.approx(1 / 3)
    errors = jnp.array([0.0, 0.05, 0.2])
    assert float(metrics.auc(errors)) == pytest.approx(float(metrics.auc(errors, 0.1))) == pytest.approx(0.5)


_POSE_METRICS = {
    "add": lambda R_e, t_e, R_g, t_g, pts: metrics.add(R_e, t_e, R_g, t_g, pts),
    "adds": lambda R_e, t_e, R_g, t_g, pts: metrics.adds(R_e, t_e, R_g, t_g, pts),
    "mssd": lambda R_e, t_e, R_g, t_g, pts: metrics.mssd(R_e, t_e, R_g, t_g, pts, np.eye(3)[None], np.zeros((1, 3))),
    "mspd": lambda R_e, t_e, R_g, t_g, pts: metrics.mspd(
        R_e, t_e, R_g, t_g, K_CENTRE, pts, np.eye(3)[None], np.zeros((1, 3))
    ),  # fmt: skip
    "projection_error": lambda R_e, t_e, R_g, t_g, pts: metrics.projection_error(R_e, t_e, R_g, t_g, K_CENTRE, pts),
}


@pytest.mark.parametrize("metric", list(_POSE_METRICS))
@pytest.mark.parametrize("wrong", range(4))
def test_a_pose_of_the_wrong_shape_is_refused_by_its_name(metric, wrong):
    args = [np.eye(3), np.array([0, 0, 1.0]), np.eye(3), np.array([0, 0, 1.0])]
    args[wrong] = args[wrong][..., :2]
    name = ["R_est", "t_est", "R_gt", "t_gt"][wrong]
    expected = r"\(\.\.\., 3, 3\), got \(3, 2\)" if wrong % 2 == 0 else r"\(\.\.\., 3\), got \(2,\)"
    with pytest.raises(ValueError, match=f"{name} must have shape {expected}"):
        _POSE_METRICS[metric](*args, np.zeros((4, 3)))


@pytest.mark.parametrize("sym_R, sym_t", [(np.eye(3), np.zeros((3, 3))), (np.ones((2, 3, 4)), np.zeros((2, 3))),
                                          (np.ones((2, 3, 3)), np.zeros((1, 3)))])  # fmt: skip
def test_symmetries_of_the_wrong_shape_are_refused(sym_R, sym_t):
    with pytest.raises(ValueError, match="sym_R must be"):
        metrics.mssd(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((4, 3)), sym_R, sym_t)


@pytest.mark.parametrize("batched", range(4))
def test_mssd_and_mspd_broadcast_a_batch_carried_by_any_one_pose_argument(batched):
    rng = np.random.default_rng(batched)
    pts = rng.uniform(-0.05, 0.05, (20, 3))
    turn = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    single = [turn(0.1), np.array([0.01, 0, 0.8]), np.eye(3), np.array([0, 0, 0.8])]
    many = [np.stack([turn(a) for a in (0.2, 0.3, 0.5, 0.8, 1.3, 2.1)]).reshape(2, 3, 3, 3),
            rng.uniform(-0.02, 0.02, (2, 3, 3)) + [0, 0, 0.8]] * 2  # fmt: skip
    args = list(single)
    args[batched] = many[batched]
    sym = (np.stack([np.eye(3), np.diag([-1.0, -1, 1])]), np.zeros((2, 3)))
    for name, metric, extra in (("mssd", metrics.mssd, ()), ("mspd", metrics.mspd, (K_CENTRE,))):
        got = np.asarray(metric(*args, *extra, pts, *sym))
        assert got.shape == (2, 3)
        for i, j in np.ndindex(2, 3):
            case = [a[i, j] if a.ndim == s.ndim + 2 else a for a, s in zip(args, single, strict=True)]
            np.testing.assert_allclose(got[i, j], brute_force(name, *case, K_CENTRE, pts, *sym), rtol=1e-5)


def test_symmetry_aware_errors_keep_the_inputs_precision_with_float64_enabled():
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (10, 3)).astype(np.float32)
    sym = (np.stack([np.eye(3), np.diag([-1.0, -1, 1])]), np.zeros((2, 3)))  # float64, as symmetry_transformations
    pose = (np.eye(3, dtype=np.float32), np.array([0.01, 0, 0.8], np.float32))
    with jax.enable_x64(True):
        for error in (metrics.mssd(*pose, *pose, pts, *sym), metrics.mspd(*pose, *pose, K_CENTRE, pts, *sym)):
            assert error.dtype == jnp.float32
