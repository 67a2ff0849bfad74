"""``pose_accuracy.pose_scores``, the one scoring function of every pose evaluation, on
estimates of known error: translations by set offsets (ADD, ADD-S and MSSD are then the
offset), turns by an object's symmetry (ADD large, ADD-S and MSSD zero), lost instances."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax.evaluation import metrics
from ctxpose_jax.evaluation.pose_accuracy import MSPD_PIXELS, MSSD_FRACTIONS, pose_scores
from ctxpose_jax.evaluation.scores import POSE_SCORES, pose_score_keys

# A box 0.2 x 0.1 x 0.06 m: symmetric under the turn by 180 degrees about z (its discrete symmetry).
CORNERS = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.05, 0.05) for z in (-0.03, 0.03)], np.float64)
RNG = np.random.default_rng(0)
TURN_Z = np.diag([-1.0, -1.0, 1.0])
_INSIDE = RNG.uniform(-1, 1, (150, 3)) * [0.1, 0.05, 0.03]
POINTS = np.concatenate([CORNERS, _INSIDE, _INSIDE @ TURN_Z])  # the points as symmetric as the box
DIAMETER = float(np.linalg.norm(CORNERS[0] - CORNERS[-1]))
SYM_R, SYM_T = np.stack([np.eye(3), TURN_Z]), np.zeros((2, 3))
K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
OFFSETS = np.array([0.002, 0.01, 0.019, 0.03, 0.08, 0.2])  # metres, along x


def _truth(n):
    angle = np.linspace(0.3, 2.0, n)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1, -s, c
    t = np.stack([np.linspace(-0.05, 0.05, n), np.zeros(n), np.full(n, 0.8)], -1)
    return R, t


def _scores(R_est, t_est, R_gt, t_gt, lost, symmetric):
    n = len(R_est)
    return pose_scores(R_est, t_est, R_gt, t_gt, np.broadcast_to(K, (n, 3, 3)), lost, POINTS, symmetric, SYM_R, SYM_T,
                       DIAMETER)  # fmt: skip


def _adds_brute(R_est, t_est, R_gt, t_gt):
    errors = []
    for Re, te, Rg, tg in zip(R_est, t_est, R_gt, t_gt, strict=True):
        est, gt = POINTS @ Re.T + te, POINTS @ Rg.T + tg
        errors.append(np.linalg.norm(gt[:, None] - est[None], axis=-1).min(axis=1).mean())
    return np.array(errors)


def _mspd_brute(R_est, t_est, R_gt, t_gt):
    def project(R, t):
        x = POINTS @ R.T + t
        return (x[:, :2] / x[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]

    return np.array([
        min(np.max(np.linalg.norm(project(Re, te) - project(Rg @ S, tg), axis=1)) for S in SYM_R)
        for Re, te, Rg, tg in zip(R_est, t_est, R_gt, t_gt, strict=True)
    ])  # fmt: skip


@pytest.mark.parametrize("symmetric", [False, True])
def test_translated_estimates_score_their_offsets(symmetric):
    n = len(OFFSETS)
    R_gt, t_gt = _truth(n)
    t_est = t_gt + OFFSETS[:, None] * [1.0, 0, 0]
    lost = np.zeros(n, bool)
    scores = _scores(R_gt, t_est, R_gt, t_gt, lost, symmetric)
    # A pure translation moves every point by the offset: ADD = MSSD = offset; ADD-S (nearest points) is less.
    adds = _adds_brute(R_gt, t_est, R_gt, t_gt)
    assert np.all(adds < OFFSETS) and adds[-1] > 0.1 * DIAMETER
    errors = adds if symmetric else OFFSETS
    assert scores["add_accuracy"] == pytest.approx(np.mean(errors < 0.1 * DIAMETER))
    assert scores["median_error_m"] == pytest.approx(np.median(errors), abs=1e-5)
    expected_mssd = np.mean([np.mean(OFFSETS < f * DIAMETER) for f in MSSD_FRACTIONS])
    assert scores["ar_mssd"] == pytest.approx(expected_mssd)
    mspd = _mspd_brute(R_gt, t_est, R_gt, t_gt)
    assert scores["ar_mspd"] == pytest.approx(np.mean([np.mean(mspd < p) for p in MSPD_PIXELS]))
    # The ADD-S AUC up to 10 cm of these offsets (the area under the accuracy curve, as a fraction).
    thresholds = np.linspace(0, 0.1, 1001)
    expected_auc = np.mean([np.mean(adds < th) for th in thresholds])
    assert scores["adds_auc"] == pytest.approx(expected_auc, abs=0.002)


def test_a_turn_by_the_symmetry_is_right_for_add_s_and_wrong_for_add():
    n = 4
    R_gt, t_gt = _truth(n)
    R_est = R_gt @ TURN_Z  # the same surface, every point moved to its mirror across z
    t_est = t_gt + [0.003, 0, 0]
    lost = np.zeros(n, bool)
    turned_add = float(np.min(metrics.add(jnp.asarray(R_est), jnp.asarray(t_est), jnp.asarray(R_gt),
                                          jnp.asarray(t_gt), jnp.asarray(POINTS))))  # fmt: skip
    assert turned_add > DIAMETER * 0.3
    symmetric = _scores(R_est, t_est, R_gt, t_gt, lost, True)
    plain = _scores(R_est, t_est, R_gt, t_gt, lost, False)
    assert symmetric["add_accuracy"] == 1.0 and plain["add_accuracy"] == 0.0
    assert symmetric["median_error_m"] < 0.004 < turned_add <= plain["median_error_m"]
    # MSSD and MSPD take the symmetry from sym_R whatever ADD or ADD-S is used: 3 mm off.
    assert symmetric["ar_mssd"] == plain["ar_mssd"] == pytest.approx(1.0)
    assert plain["adds_auc"] == symmetric["adds_auc"] > 0.9


def test_lost_instances_are_failures_whatever_their_pose():
    n = 4
    R_gt, t_gt = _truth(n)
    lost = np.array([True, False, True, False])
    scores = _scores(R_gt, t_gt, R_gt, t_gt, lost, False)  # exact poses, two of them lost
    assert scores["add_accuracy"] == 0.5 and scores["ar_mssd"] == 0.5 and scores["ar_mspd"] == 0.5
    # The median is over all instances, a lost one as an infinite error: None once half are lost.
    assert scores["median_error_m"] is None
    one_lost = _scores(R_gt, t_gt, R_gt, t_gt, np.array([True, False, False, False]), False)
    assert one_lost["median_error_m"] == pytest.approx(0.0, abs=1e-6)
    with_vsd = pose_scores(R_gt, t_gt, R_gt, t_gt, np.broadcast_to(K, (n, 3, 3)), lost, POINTS, False, SYM_R, SYM_T,
                           DIAMETER, vsd_errors=np.zeros((n, len(metrics.VSD_TAUS))))  # fmt: skip
    assert with_vsd["ar_vsd"] == 0.5 and with_vsd["ar"] == pytest.approx(0.5)


def test_the_tree_add_s_is_metrics_adds():
    from ctxpose_jax.evaluation.pose_accuracy import _adds_by_tree
    from ctxpose_jax.lib3d import geometry

    rng = np.random.default_rng(3)
    q = rng.standard_normal((5, 4))
    R_est = np.asarray(geometry.quaternion_to_matrix(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True))))
    R_gt, t_gt = _truth(5)
    t_est = t_gt + rng.normal(0, 0.02, (5, 3))
    expected = metrics.adds(jnp.asarray(R_est), jnp.asarray(t_est), jnp.asarray(R_gt), jnp.asarray(t_gt),
                            jnp.asarray(POINTS))  # fmt: skip
    np.testing.assert_allclose(_adds_by_tree(R_est, t_est, R_gt, t_gt, POINTS), expected, rtol=1e-5, atol=1e-7)


def test_pose_scores_are_the_declared_scores_and_the_tables_show_each():
    from ctxpose_jax.evaluation import tables

    R, t = _truth(3)
    lost = np.zeros(3, bool)
    without = _scores(R, t, R, t, lost, False)
    assert list(without) == [*pose_score_keys(with_depth=False), "median_error_m"]
    n = len(metrics.VSD_TAUS)
    with_vsd = pose_scores(R, t, R, t, np.broadcast_to(K, (3, 3, 3)), lost, POINTS, False, SYM_R, SYM_T, DIAMETER,
                           vsd_errors=np.zeros((3, n)))  # fmt: skip
    assert set(with_vsd) == {*pose_score_keys(), "median_error_m"} and with_vsd["ar"] == 1.0
    header = tables.scores_table({"objects": {}, "mean": without, "all": without}).splitlines()[0]
    assert header.endswith(" | ".join(s.title for s in POSE_SCORES if not s.needs_depth) + " |")


class _KnownPoses:
    """A pose model whose estimate after ``k`` refinements is the truth moved ``k`` cm along x, and
    after the last one also turned by the box's symmetry (whatever the networks' inputs)."""

    def __init__(self, R_gt, t_gt):
        self.R_gt, self.t_gt = R_gt, t_gt

    def estimate_pose(self, params, batch, iterations):
        stages = np.arange(iterations + 1)
        t = self.t_gt[None] + 0.01 * stages[:, None, None] * np.array([1.0, 0, 0])
        R = np.broadcast_to(self.R_gt, (iterations + 1, *self.R_gt.shape)).copy()
        R[-1] = R[-1] @ TURN_Z
        return types.SimpleNamespace(rotations=jnp.asarray(R, jnp.float32), translations=jnp.asarray(t, jnp.float32))


def _sample(R_gt, t_gt, obj, symmetric, crop_size=8):
    """The box's sample at ``(R_gt, t_gt)``: its cloud is its model points there (no noise)."""
    from ctxpose_jax.data.input_pipeline import Sample

    target = (POINTS @ np.asarray(R_gt).T + t_gt).astype(np.float32)
    return Sample(np.zeros((crop_size, crop_size, 3), np.float32), target, np.zeros(len(POINTS), np.int32),
                  POINTS.astype(np.float32), target, np.asarray(R_gt, np.float32), np.asarray(t_gt, np.float32),
                  obj, symmetric)  # fmt: skip


def _batch(R_gt, t_gt, symmetric):
    from ctxpose_jax.data.input_pipeline import PipelineConfig, stack_samples

    pipeline = PipelineConfig(num_points=len(POINTS), num_model_points=len(POINTS), crop_size=8)
    return stack_samples([_sample(R, t, 0, sym) for R, t, sym in zip(R_gt, t_gt, symmetric, strict=True)], pipeline)


def test_eval_step_scores_every_stage_of_known_poses_and_appends_icp():
    from ctxpose_jax.evaluation.pose_accuracy import eval_step

    R_gt, t_gt = _truth(2)
    model, batch = _KnownPoses(R_gt, t_gt), _batch(R_gt, t_gt, [False, True])
    out = eval_step(None, batch, model=model, iterations=2)
    assert {k: v.shape for k, v in out.items()} == {"add": (3, 2), "adds": (3, 2), "train_distance": (3, 2),
        "rotation_error": (3, 2), "translation_error": (3, 2), "R": (3, 2, 3, 3), "t": (3, 2, 3)}  # fmt: skip
    # Stages 0 and 1: a translation of 0 and 1 cm, every error the offset (ADD-S less).
    np.testing.assert_allclose(out["add"][:2], [[0, 0], [0.01, 0.01]], atol=1e-6)
    np.testing.assert_allclose(out["translation_error"], [[0, 0], [0.01, 0.01], [0.02, 0.02]], atol=1e-6)
    np.testing.assert_allclose(out["rotation_error"][:2], 0.0, atol=0.05)
    assert np.all(np.asarray(out["adds"][1]) < 0.01)
    # Stage 2 is also turned by the symmetry: 180 degrees, ADD far off, ADD-S 2 cm or less; the
    # training distance is ADD for the non-symmetric row and the nearest-point one for the symmetric.
    np.testing.assert_allclose(out["rotation_error"][2], 180.0, atol=0.05)
    assert np.all(np.asarray(out["add"][2]) > 0.05) and np.all(np.asarray(out["adds"][2]) <= 0.02 + 1e-6)
    np.testing.assert_allclose(out["train_distance"][:, 0], out["add"][:, 0], rtol=1e-5, atol=1e-6)
    # (DenseFusion's direction: each estimated point to its nearest true one)
    nearest = _adds_brute(R_gt[None, 1].repeat(3, 0), t_gt[None, 1].repeat(3, 0), np.asarray(out["R"][:, 1]),
                          np.asarray(out["t"][:, 1]))  # fmt: skip
    np.testing.assert_allclose(out["train_distance"][:, 1], nearest, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out["adds"][2], _adds_brute(np.asarray(out["R"][2]), np.asarray(out["t"][2]), R_gt,
                                                            t_gt), rtol=1e-4)  # fmt: skip
    # ICP from stage 1 onto the object's own cloud takes the 1 cm back; it is one more stage.
    fitted = eval_step(None, batch, model=model, iterations=2, icp_iterations=20, icp_from=1)
    assert fitted["add"].shape == (4, 2) and np.all(np.asarray(fitted["add"][3]) < 1e-3)
    np.testing.assert_array_equal(fitted["add"][:3], out["add"])
    with pytest.raises(ValueError, match=r"icp_from must be a refinement count in 0..2, got 3"):
        eval_step(None, batch, model=model, iterations=2, icp_iterations=5, icp_from=3)
    with pytest.raises(
        ValueError, match=r"^verification needs the batch's depth windows \(PipelineConfig.fit_window\)$"
    ):
        from ctxpose_jax.pose.verification import VerificationConfig

        eval_step(None, batch, model=model, iterations=2, verification=VerificationConfig())


class _CentroidPoses:
    """A pose model that puts the model, unturned, at its cloud's centroid, moved ``k`` cm along x after
    ``k`` refinements: for the instances of :class:`_Instances` the truth, then known offsets."""

    def estimate_pose(self, params, batch, iterations):
        stages = jnp.arange(iterations + 1, dtype=jnp.float32)
        centre = jnp.mean(batch.points, axis=1) - jnp.asarray(POINTS.mean(0), jnp.float32)
        t = centre[None] + 0.01 * stages[:, None, None] * jnp.array([1.0, 0, 0])
        R = jnp.broadcast_to(jnp.eye(3), (iterations + 1, batch.points.shape[0], 3, 3))
        return types.SimpleNamespace(rotations=R, translations=t)


class _Instances:
    """Five instances of the box, unturned, at known places; the fourth lost."""

    object_ids = [4, 8]

    def __init__(self, n=5):
        self.n, self.draws = n, {}

    def __len__(self):
        return self.n

    def sample(self, i, pipeline, rng):
        from ctxpose_jax.data.input_pipeline import Lost

        self.draws[i] = int(rng.integers(1 << 30))
        if i == 3:
            return Lost(1, "too few points")
        return _sample(np.eye(3), np.array([0.02 * i, -0.01, 0.7 + 0.05 * i]), i % 2, False, pipeline.crop_size)


def test_evaluate_split_scores_every_instance_once_in_order_with_the_lost_ones_marked():
    from ctxpose_jax.data.input_pipeline import PipelineConfig
    from ctxpose_jax.evaluation.pose_accuracy import evaluate_split, evaluation_batches

    pipeline = PipelineConfig(num_points=len(POINTS), num_model_points=len(POINTS), crop_size=8)
    batches = list(evaluation_batches(_Instances(), pipeline, batch_size=2, seed=0))
    assert [idx for idx, _ in batches] == [[0, 1], [2, 3], [4]]
    assert [b.valid.tolist() for _, b in batches] == [[True, True], [True, False], [True, False]]
    assert batches[2][1].obj.tolist() == [0, 0] and batches[1][1].obj.tolist() == [0, 1]  # the lost keep theirs

    model = _CentroidPoses()  # one instance: calls of one stage list and batch size reuse its compiled step
    res = evaluate_split(model, None, _Instances(), pipeline, iterations=2, batch_size=2)
    assert res["obj_id"].tolist() == [4, 8, 4, 8, 4] and res["lost"].tolist() == [False, False, False, True, False]
    found = ~res["lost"]
    for key in ("add", "adds", "train_distance", "rotation_error", "translation_error"):
        assert res[key].shape == (3, 5)
    np.testing.assert_allclose(res["add"][:, found], np.array([[0.0], [0.01], [0.02]]).repeat(4, 1), atol=1e-5)
    np.testing.assert_allclose(res["translation_error"][:, found], res["add"][:, found], atol=1e-5)
    assert np.all(res["rotation_error"][:, found] < 0.05)
    assert np.isfinite(res["seconds_per_instance"]) and res["seconds_per_instance"] > 0
    one = evaluate_split(model, None, _Instances(), pipeline, iterations=0, batch_size=8)
    assert one["add"].shape == (1, 5) and np.isnan(one["seconds_per_instance"])  # one batch: compiling, not timed
    # By default 8 a batch, the points chosen by generators seeded with (0, instance).
    nine = _Instances(9)
    assert np.isfinite(evaluate_split(model, None, nine, pipeline, iterations=0)["seconds_per_instance"])
    assert nine.draws == {i: int(np.random.default_rng([0, i]).integers(1 << 30)) for i in range(9)}
    reseeded = _Instances()
    evaluate_split(model, None, reseeded, pipeline, iterations=0, seed=3)
    assert reseeded.draws == {i: int(np.random.default_rng([3, i]).integers(1 << 30)) for i in range(5)}
    # ICP (from the refinement count icp_from, 0 by default) is one more stage; here it takes the offsets back.
    fitted = evaluate_split(model, None, _Instances(), pipeline, iterations=0, icp_iterations=10)
    assert fitted["add"].shape == (2, 5) and np.all(fitted["add"][1, found] < 1e-3)
    later = evaluate_split(model, None, _Instances(), pipeline, iterations=2, icp_iterations=10,
                           icp_from=2)  # fmt: skip
    assert later["add"].shape == (4, 5) and np.all(later["add"][3, found] < 1e-3)
    np.testing.assert_allclose(later["add"][:3], res["add"], atol=1e-6)


def _with_window(sample, fill, size):
    from ctxpose_jax.lib3d.depth_fit import DepthWindow

    cells = np.full((size, size), fill, np.float32)
    window = DepthWindow(cells, cells, cells, cells, np.array([0, 0, 8, 8], np.float32), K.astype(np.float32))
    return sample._replace(depth_window=window)


def _stub_verification(monkeypatch, R_true, t_true):
    """Replaces the verification by a stub that records its arguments and returns the truth
    ``(B, 3, 3)``, ``(B, 3)`` moved 5 mm along y as the verified pose (its last stage), each row's
    depth window's mean as its score."""
    from ctxpose_jax.evaluation import pose_accuracy

    calls = []

    def verified_poses(model, params, batch, window, model_points, config, iterations, icp_iterations):
        calls.append(dict(model=model, params=params, points=batch.points, window=window, model_points=model_points,
                          config=config, iterations=iterations, icp_iterations=icp_iterations))  # fmt: skip
        # The stages before the last: turned by the box's symmetry and 0.5 m off.
        last = (jnp.arange(iterations + 2) == iterations + 1)[:, None, None]
        R = jnp.where(last[..., None], R_true[None], (R_true @ TURN_Z)[None])
        t = t_true[None] + jnp.where(last, jnp.array([0.0, 0.005, 0.0]), jnp.array([0.0, 0.5, 0.0]))
        return types.SimpleNamespace(rotations=R, translations=t, score=jnp.mean(window.depth, axis=(1, 2)))

    monkeypatch.setattr(pose_accuracy.verification_lib, "verified_poses", verified_poses)
    return calls


def test_eval_step_appends_the_verified_pose_and_its_score(monkeypatch):
    from ctxpose_jax.data.input_pipeline import PipelineConfig, stack_samples
    from ctxpose_jax.evaluation.pose_accuracy import eval_step
    from ctxpose_jax.pose.verification import VerificationConfig

    R_gt, t_gt = _truth(2)
    calls = _stub_verification(monkeypatch, jnp.asarray(R_gt, jnp.float32), jnp.asarray(t_gt, jnp.float32))
    model, config = _KnownPoses(R_gt, t_gt), VerificationConfig(window=4)
    pipeline = PipelineConfig(num_points=len(POINTS), num_model_points=len(POINTS), crop_size=8, fit_window=4)
    samples = [
        _with_window(_sample(R, t, 0, False), 0.3 + 0.2 * i, 4) for i, (R, t) in enumerate(zip(R_gt, t_gt, strict=True))
    ]
    batch = stack_samples(samples, pipeline)
    params = {"weights": jnp.ones(2)}
    out = eval_step(params, batch, model=model, iterations=2, icp_iterations=20, icp_from=1, verification=config)
    # Stages 0..2, ICP, then the verified pose; its score beside the errors.
    assert out["add"].shape == (5, 2) and out["R"].shape == (5, 2, 3, 3) and out["score"].shape == (2,)
    np.testing.assert_allclose(out["score"], [0.3, 0.5], rtol=1e-6)
    np.testing.assert_allclose(out["add"][4], 0.005, atol=1e-6)
    np.testing.assert_allclose(out["translation_error"][4], 0.005, atol=1e-6)
    np.testing.assert_allclose(out["t"][4], np.asarray(t_gt) + [0, 0.005, 0], atol=1e-6)
    np.testing.assert_allclose(out["rotation_error"][4], 0.0, atol=0.05)
    plain = eval_step(params, batch, model=model, iterations=2, icp_iterations=20, icp_from=1)
    np.testing.assert_array_equal(out["add"][:4], plain["add"])
    # The verification gets the model, its parameters, the batch's cloud, windows and model points,
    # and refines each hypothesis icp_from times before the ICP iterations.
    (call,) = calls
    assert call["model"] is model and call["params"] is params and call["config"] is config
    assert (call["iterations"], call["icp_iterations"]) == (1, 20)
    np.testing.assert_array_equal(call["points"], batch.points)
    np.testing.assert_array_equal(call["model_points"], batch.model_points)
    np.testing.assert_array_equal(call["window"].depth, batch.depth_window.depth)
    # Without ICP an icp_from past the refinements is the last refinement.
    eval_step(params, batch, model=model, iterations=2, icp_from=5, verification=config)
    assert (calls[-1]["iterations"], calls[-1]["icp_iterations"]) == (2, 0)


class _WindowedInstances(_Instances):
    """:class:`_Instances` with depth windows (instance ``i``'s depth ``0.1 i``) when the pipeline asks."""

    def sample(self, i, pipeline, rng):
        from ctxpose_jax.data.input_pipeline import Lost

        self.windows = pipeline.fit_window
        sample = super().sample(i, pipeline, rng)
        if pipeline.fit_window and not isinstance(sample, Lost):
            return _with_window(sample, 0.1 * i, pipeline.fit_window)
        return sample


def test_evaluate_split_with_verification_asks_for_windows_and_reports_the_scores(monkeypatch):
    from ctxpose_jax.data.input_pipeline import PipelineConfig
    from ctxpose_jax.evaluation.pose_accuracy import evaluate_split
    from ctxpose_jax.pose.verification import VerificationConfig

    calls = _stub_verification(monkeypatch, jnp.broadcast_to(jnp.eye(3), (2, 3, 3)), jnp.zeros((2, 3)))  # batches of 2
    pipeline = PipelineConfig(num_points=len(POINTS), num_model_points=len(POINTS), crop_size=8)
    instances = _WindowedInstances()
    res = evaluate_split(_CentroidPoses(), {"shift": jnp.zeros(3)}, instances, pipeline, iterations=1, batch_size=2,
                         verification=VerificationConfig(window=6))  # fmt: skip
    assert instances.windows == 6 and calls[0]["window"].depth.shape == (2, 6, 6)
    assert set(calls[0]["params"]) == {"shift"}  # the parameters reach the verification
    assert res["add"].shape == (3, 5) and res["score"].shape == (5,)
    found = ~res["lost"]
    np.testing.assert_allclose(res["score"][found], [0.0, 0.1, 0.2, 0.4], atol=1e-6)
    assert "score" not in evaluate_split(_CentroidPoses(), None, _Instances(), pipeline, iterations=1, batch_size=2)


def test_add_accuracy_is_strictly_below_the_threshold_and_counts_the_lost():
    from ctxpose_jax.evaluation.pose_accuracy import add_accuracy

    errors = np.array([0.01, 0.05, 0.049, 0.2])  # 0.05 is exactly 0.1 of the diameter 0.5: not below it
    assert add_accuracy(errors, np.zeros(4, bool), 0.5) == 0.5
    assert add_accuracy(errors, [True, False, False, False], 0.5) == 0.25  # a lost instance fails whatever its error
    assert add_accuracy(errors, np.zeros(4, bool), 0.5, k=0.3) == 0.75
    assert add_accuracy([], [], 0.5) == 0.0


def test_mspd_thresholds_scale_with_the_image_width():
    # A translation along x moves the nearest point most: MSPD is linear in it.
    R_gt, t_gt = _truth(1)
    one_mm = _mspd_brute(R_gt, t_gt + [0.001, 0, 0], R_gt, t_gt)[0]
    t_est = t_gt + [0.001 * 5.003 / one_mm, 0, 0]  # 5.003 px: just over the 5 px threshold
    assert _mspd_brute(R_gt, t_est, R_gt, t_gt)[0] == pytest.approx(5.003, abs=1e-6)
    args = (R_gt, t_est, R_gt, t_gt, K[None], np.zeros(1, bool), POINTS, False, SYM_R, SYM_T, DIAMETER)
    assert pose_scores(*args)["ar_mspd"] == pytest.approx(0.9)  # all thresholds but 5 px
    assert pose_scores(*args, image_width=641)["ar_mspd"] == pytest.approx(1.0)  # 5 px * 641 / 640 > 5.003
    assert pose_scores(*args, image_width=1280)["ar_mspd"] == pytest.approx(1.0)


def test_evaluate_split_times_the_batches_after_the_first(monkeypatch):
    from ctxpose_jax.data.input_pipeline import PipelineConfig
    from ctxpose_jax.evaluation import pose_accuracy

    ticks = iter(range(0, 1000, 2))  # each reading of the clock 2 s after the last
    monkeypatch.setattr(pose_accuracy, "time", types.SimpleNamespace(perf_counter=lambda: float(next(ticks))))
    pipeline = PipelineConfig(num_points=len(POINTS), num_model_points=len(POINTS), crop_size=8)
    res = pose_accuracy.evaluate_split(_CentroidPoses(), None, _Instances(), pipeline, iterations=0, batch_size=2)
    assert res["seconds_per_instance"] == pytest.approx(1.0)  # batches 2 and 3: 2 s each for 2 rows each


def test_the_threshold_k_reaches_the_accuracy_and_vsd_counts_strictly_below_each_threshold():
    from ctxpose_jax.evaluation.pose_accuracy import VSD_THRESHOLDS

    n = len(OFFSETS)
    R_gt, t_gt = _truth(n)
    t_est = t_gt + OFFSETS[:, None] * [1.0, 0, 0]
    args = (R_gt, t_est, R_gt, t_gt, np.broadcast_to(K, (n, 3, 3)), np.zeros(n, bool), POINTS, False, SYM_R, SYM_T,
            DIAMETER)  # fmt: skip
    for k in (0.05, 0.1, 0.3):
        assert pose_scores(*args, k=k)["add_accuracy"] == pytest.approx(np.mean(OFFSETS < k * DIAMETER))
    # VSD errors exactly at the first threshold are not below it.
    vsd = np.broadcast_to(VSD_THRESHOLDS[0], (n, len(metrics.VSD_TAUS)))
    assert pose_scores(*args, vsd_errors=vsd)["ar_vsd"] == pytest.approx(0.9)


class _ParamsChecked(_KnownPoses):
    def estimate_pose(self, params, batch, iterations):
        assert params is self.params
        return super().estimate_pose(params, batch, iterations)


def test_eval_step_passes_the_parameters_and_fits_icp_from_the_network_pose_by_default():
    from ctxpose_jax.evaluation.pose_accuracy import eval_step
    from ctxpose_jax.lib3d import icp

    R_gt, t_gt = _truth(2)
    model, batch = _ParamsChecked(R_gt, t_gt), _batch(R_gt, t_gt, [False, False])
    model.params = {"w": 1.0}
    out = eval_step(model.params, batch, model=model, iterations=2, icp_iterations=1)
    assert out["R"].shape == (4, 2, 3, 3)  # one ICP iteration is a stage too
    # From stage 0 (the network's pose), one iteration: what icp_each gives for one iteration from there.
    start = np.asarray(out["t"][0]) + [0.004, 0.0, 0.0]
    model.t_gt = start.astype(np.float32)
    moved = eval_step(model.params, batch, model=model, iterations=2, icp_iterations=1)
    one = icp.icp_each(moved["R"][0], moved["t"][0], jnp.asarray(batch.points), jnp.asarray(batch.model_points), 1)
    np.testing.assert_allclose(moved["t"][3], one.translation, atol=1e-6)
    later = icp.icp_each(moved["R"][1], moved["t"][1], jnp.asarray(batch.points), jnp.asarray(batch.model_points), 1)
    assert not np.allclose(one.translation, later.translation, atol=1e-4)
    thirty = icp.icp_each(moved["R"][0], moved["t"][0], jnp.asarray(batch.points), jnp.asarray(batch.model_points),
                          30)  # fmt: skip
    assert not np.allclose(one.translation, thirty.translation, atol=1e-5)
