"""From frame to poses: segmenter training, Predictor, the predict CLI and evaluate.py,
end to end on tiny synthetic data."""

import json
import pathlib
import re
import shutil
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest
import tiny_training
from trees import assert_trees_close

from ctxpose_jax.data import bop
from ctxpose_jax.evaluation import bop_results, predictor_accuracy, segmentation_accuracy, tables
from ctxpose_jax.inference.predictor import Detection, Predictor, _bucket
from ctxpose_jax.io import checkpoints
from ctxpose_jax.io.frames import read_camera

ROOT = pathlib.Path(__file__).resolve().parents[1]
SEGMENTER = ["segmenter.batch_size=2", "segmenter.network.scale=0.25"]


def train(workdir, data_dir, *extra):
    return tiny_training.train(workdir, data_dir, *SEGMENTER, *extra)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_pose_run, tiny_data_dir):
    """The tiny pose run's workdir with a tiny segmenter trained into it, and their data."""
    workdir = tmp_path_factory.mktemp("predict_work") / "workdir"
    shutil.copytree(tiny_pose_run, workdir)
    train(workdir, tiny_data_dir, "--stage", "segmenter", "segmenter.steps=12", "segmenter.snapshot_every=4")
    return workdir, tiny_data_dir


@pytest.fixture(scope="module")
def predictor(trained):
    """The networks' poses alone: no ICP, no verification (the tiny model's poses would not fit the depth)."""
    return Predictor.load(trained[0], icp_iterations=0, verification=None)


@pytest.fixture(scope="module")
def test_frame(trained):
    dataset = bop.BopDataset(trained[1], "test")
    frame, instances = dataset.frame_instances(dataset.frame_groups()[0])
    return frame, instances


def test_segmenter_stage_writes_model_report_and_resumes(trained):
    workdir, data_dir = trained
    assert (workdir / "segmenter" / "segmenter.json").is_file()
    report = (workdir / "segmenter_report.md").read_text()
    assert "Mean IoU" in report and report.count("| mean |") == 1
    results = json.loads((workdir / "segmenter_results.json").read_text())
    assert 0.0 <= results["mean"]["iou"] <= 1.0 and results["background_iou"] > 0.5
    assert len(list((workdir / "segmenter_pictures").glob("*.png"))) == 3  # two test frames and the confusion
    losses = [json.loads(line)["loss"] for line in (workdir / "segmenter_metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 12 and np.mean(losses[-3:]) < np.mean(losses[:3])
    run = train(workdir, data_dir, "--stage", "segmenter", "segmenter.steps=14")
    assert "resumed the segmenter from step 12" in run.stdout
    losses = (workdir / "segmenter_metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in losses] == list(range(1, 15))


def test_segmenter_snapshots_are_the_segmenter_at_their_steps(trained):
    from ctxpose_jax.io import checkpoints

    workdir, _ = trained
    snapshots = sorted(p.name for p in (workdir / "segmenter_snapshots").iterdir())
    assert snapshots == ["step_000004", "step_000008"]  # every 4 of the first run's 12 (the 12th: segmenter/)
    _, early, early_meta = checkpoints.load_segmenter(workdir / "segmenter_snapshots" / "step_000004")
    _, late, late_meta = checkpoints.load_segmenter(workdir / "segmenter_snapshots" / "step_000008")
    _, final, final_meta = checkpoints.load_segmenter(workdir / "segmenter")
    assert (early_meta.step, late_meta.step) == (4, 8) and final_meta.step >= 12
    changes = [
        max(
            float(np.abs(np.asarray(a) - np.asarray(b)).max())
            for a, b in zip(*map(jax.tree_util.tree_leaves, pair), strict=True)
        )
        for pair in [(early, late), (late, final)]
    ]
    assert min(changes) > 0  # trained on between the snapshots


def test_a_negative_snapshot_interval_is_refused_before_any_data_is_rendered(tmp_path):
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training.train_segmenter import train_and_evaluate_segmenter

    config = config_lib.TrainConfig()
    bad = config._replace(segmenter=config.segmenter._replace(snapshot_every=-1))
    with pytest.raises(ValueError, match="segmenter.snapshot_every must be >= 0"):
        train_and_evaluate_segmenter(bad, tmp_path)
    assert not (tmp_path / "segmenter_config.json").exists()


def test_balanced_class_weights_come_from_the_training_labels(trained):
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.segmentation import semantic
    from ctxpose_jax.training.train_segmenter import _class_weights

    dataset = bop.BopDataset(trained[1], "train")
    groups = dataset.frame_groups()
    classes = len(dataset.object_ids) + 1
    frame, _ = dataset.frame_instances(groups[0])
    size = semantic.network_size(*frame.depth.shape, 0.25)
    config = config_lib.TrainConfig()
    plain = _class_weights(dataset, groups, config, size, classes)
    np.testing.assert_array_equal(plain, [1.0] + [5.0] * (classes - 1))
    config = config._replace(segmenter=config.segmenter._replace(balance=True))
    balanced = _class_weights(dataset, groups, config, size, classes)
    counts = sum(np.bincount(dataset.frame_labels(g)[2].ravel(), minlength=classes) for g in groups)  # full size
    assert balanced[0] == 1.0 and np.ptp(balanced[1:]) > 0
    totals = (balanced * counts)[1:][counts[1:] > 0]
    np.testing.assert_allclose(totals, totals.mean(), rtol=0.15)  # every object the same total weight ...
    np.testing.assert_allclose(totals.sum(), 5.0 * counts[1:].sum(), rtol=0.05)  # ... the objects' total kept


def test_predict_with_masks_returns_one_pose_per_object(predictor, test_frame):
    frame, instances = test_frame
    masks = {i.obj_id: i.mask for i in instances}
    detections = predictor.predict(frame.rgb, frame.depth, frame.K, masks=masks, iterations=2)
    assert [d.obj_id for d in detections] == sorted(masks)
    for d in detections:
        assert d.lost is None and 0 < d.confidence
        np.testing.assert_allclose(d.R @ d.R.T, np.eye(3), atol=1e-5)
        assert np.all(np.isfinite(d.t)) and d.rotations.shape == (3, 3, 3)
        np.testing.assert_allclose(d.rotations[-1], d.R, atol=1e-6)
    # Batching the frame's objects into one call gives what each object gets alone.
    first = instances[0]
    alone = predictor.predict(frame.rgb, frame.depth, frame.K, masks={first.obj_id: first.mask}, iterations=2)[0]
    together = next(d for d in detections if d.obj_id == first.obj_id)
    np.testing.assert_allclose(alone.t, together.t, atol=1e-5)
    np.testing.assert_allclose(alone.R, together.R, atol=1e-4)


def test_batches_pad_to_few_sizes_and_waste_at_most_a_third():
    sizes = [_bucket(n) for n in range(1, 50)]
    assert sorted(set(sizes)) == [1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64]
    assert all(n <= b and b - n <= b / 3 for n, b in zip(range(1, 50), sizes, strict=True))


def test_predict_with_the_segmenter(trained, predictor, test_frame):
    frame, instances = test_frame
    ids = [i.obj_id for i in instances]
    detections, times = predictor.predict_with_times(frame.rgb, frame.depth, frame.K, object_ids=ids)
    assert [d.obj_id for d in detections] == ids
    # An undertrained segmenter may miss objects: those must be lost with the reason, never posed.
    for d in detections:
        assert (d.lost is None) == (d.R is not None)
        if d.lost is not None:
            assert d.lost in ("not found by the segmenter", "empty mask") or d.lost.startswith("too few points")
    assert times.segmentation > 0 and times.total >= times.segmentation
    labels = predictor.segment(frame.rgb)
    assert labels.shape == frame.depth.shape and 0 <= labels.min() and labels.max() <= len(predictor.object_ids)
    every = Predictor.load(trained[0], one_region=False, icp_iterations=0, verification=None)
    assert predictor.one_region and not every.one_region and not every.with_icp(0, {}).one_region
    all_labels = every.segment(frame.rgb)
    kept = labels > 0
    np.testing.assert_array_equal(labels[kept], all_labels[kept])  # one region only removes pixels
    for k in range(1, len(predictor.object_ids) + 1):
        assert cv2.connectedComponents((labels == k).astype(np.uint8), connectivity=8)[0] <= 2


def test_objects_that_cannot_be_estimated_are_lost_with_a_reason(predictor, test_frame):
    frame, instances = test_frame
    a, b = instances[0], instances[1]
    no_depth = frame.depth.copy()
    no_depth[b.mask] = 0.0
    masks = {a.obj_id: np.zeros_like(a.mask), b.obj_id: b.mask}
    detections = {d.obj_id: d for d in predictor.predict(frame.rgb, no_depth, frame.K, masks=masks)}
    assert detections[a.obj_id].lost == "empty mask" and detections[a.obj_id].R is None
    assert detections[b.obj_id].lost.startswith("too few points") and detections[b.obj_id].t is None
    missing = predictor.predict(frame.rgb, frame.depth, frame.K, object_ids=[a.obj_id], masks={})[0]
    assert missing.lost == "no mask given"


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: (f.rgb.astype(np.float32), f.depth, f.K), "uint8"),
        (lambda f: (f.rgb, f.depth[:-1], f.K), "differ in size"),
        (lambda f: (f.rgb, (f.depth * 1000).astype(np.uint16), f.K), "float metres"),
        (lambda f: (f.rgb, f.depth, np.full((3, 3), np.nan)), "finite"),
        (lambda f: (f.rgb, np.zeros_like(f.depth), f.K), "no valid"),
    ],
)
def test_bad_input_gets_a_clear_error(predictor, test_frame, change, message):
    frame, instances = test_frame
    with pytest.raises(ValueError, match=message):
        predictor.predict(*change(frame), masks={instances[0].obj_id: instances[0].mask})


def test_unknown_objects_and_bad_masks_are_rejected(predictor, test_frame):
    frame, instances = test_frame
    with pytest.raises(ValueError, match="unknown object ids"):
        predictor.predict(frame.rgb, frame.depth, frame.K, object_ids=[999])
    with pytest.raises(ValueError, match=r"masks\[\d+\] must be"):
        predictor.predict(frame.rgb, frame.depth, frame.K, masks={instances[0].obj_id: np.ones((4, 4), bool)})


def test_predict_cli_writes_json_and_overlay(trained, predictor, test_frame, tmp_path):
    workdir, data_dir = trained
    frame, instances = test_frame
    cv2.imwrite(str(tmp_path / "rgb.png"), frame.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(frame.depth * 10000).astype(np.uint16))  # 0.1 mm units
    (tmp_path / "cam.json").write_text(json.dumps({"cam_K": np.asarray(frame.K).ravel().tolist(), "depth_scale": 0.1}))
    K, scale = read_camera(tmp_path / "cam.json")
    np.testing.assert_allclose(K, frame.K)
    assert scale == 0.1
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "ctxpose_jax.cli.predict",
            "--checkpoint",
            str(workdir),
            "--rgb",
            str(tmp_path / "rgb.png"),
            "--depth",
            str(tmp_path / "depth.png"),
            "--camera",
            str(tmp_path / "cam.json"),
            "--out",
            str(tmp_path / "out"),
            "--objects",
            *[str(i.obj_id) for i in instances],
            "--icp",
            "0",
            "--hypotheses",
            "0",
        ],
        capture_output=True,
        timeout=600,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    out = json.loads((tmp_path / "out" / "predictions.json").read_text())["frames"][0]
    assert [o["obj_id"] for o in out["objects"]] == [i.obj_id for i in instances]
    for o in out["objects"]:
        assert ("R" in o) == (o["lost"] is None)
    assert cv2.imread(str(tmp_path / "out" / "overlay.png")).shape == frame.rgb.shape
    # The command's poses are the in-process Predictor's on the same (0.1 mm) depth.
    depth = np.round(frame.depth * 10000).astype(np.uint16).astype(np.float32) * np.float32(0.1 * 1e-3)
    expected = predictor.predict(frame.rgb, depth, K, [i.obj_id for i in instances])
    found = [d for d in expected if d.lost is None]
    assert found, "every object lost: the comparison would check nothing"
    for o, d in zip(out["objects"], expected, strict=True):
        assert o["lost"] == d.lost
        if d.lost is None:
            np.testing.assert_allclose(o["R"], d.R, atol=1e-5)
            np.testing.assert_allclose(o["t"], d.t, atol=1e-6)
    # The BOP results file holds the same poses (t in mm) for the found objects, read back by the BOP reader.
    rows = bop.load_results_csv(tmp_path / "out" / "results_bop.csv")
    assert [r.obj_id for r in rows] == [d.obj_id for d in found]
    for r, d in zip(rows, found, strict=True):
        assert (r.scene_id, r.im_id) == (0, 0) and r.score == pytest.approx(d.confidence, rel=1e-5) and r.time > 0
        np.testing.assert_allclose(r.R, d.R, atol=1e-6)
        np.testing.assert_allclose(r.t, d.t, atol=1e-6)


def test_predict_cli_bad_files_end_in_one_line_and_exit_code_2(tmp_path, capsys):
    from ctxpose_jax.cli import predict

    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth.png"), np.zeros((8, 8), np.uint16))
    (tmp_path / "cam.json").write_text("{not json")
    common = ["--checkpoint", str(tmp_path / "no_model"), "--out", str(tmp_path / "out")]
    cases = [
        (["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"), "--camera",
          str(tmp_path / "cam.json")], "cam.json: cannot read camera JSON"),
        (["--rgb", str(tmp_path / "missing.png"), "--depth", str(tmp_path / "depth.png"), "--camera",
          str(tmp_path / "cam.json")], "missing.png: missing image"),
        (["--rgb", str(tmp_path / "rgb.png")], "give --depth, --camera"),
        (["--scene", str(tmp_path)], "neither a BOP scene (scene_camera.json) nor a split of scenes"),
    ]  # fmt: skip
    for arguments, message in cases:
        with pytest.raises(SystemExit) as stop:
            predict.main([*common, *arguments])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    (tmp_path / "cam.json").write_text(json.dumps({"cam_K": [500, 0, 4, 0, 500, 4, 0, 0, 1]}))
    with pytest.raises(SystemExit) as stop:  # a checkpoint that is not a model directory: one line too
        predict.main([*common, "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
                      "--camera", str(tmp_path / "cam.json")])  # fmt: skip
    assert stop.value.code == 2 and "no_model" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_predict_cli_with_icp_against_the_models(trained, test_frame, tmp_path):
    workdir, data_dir = trained
    frame, instances = test_frame
    cv2.imwrite(str(tmp_path / "rgb.png"), frame.rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "depth.png"), np.round(frame.depth * 1000).astype(np.uint16))
    (tmp_path / "cam.json").write_text(json.dumps({"cam_K": np.asarray(frame.K).ravel().tolist()}))
    command = [sys.executable, "-m", "ctxpose_jax.cli.predict", "--checkpoint", str(workdir),
               "--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
               "--camera", str(tmp_path / "cam.json"), "--objects", *[str(i.obj_id) for i in instances],
               "--icp-points", "1000", "--hypotheses", "0"]  # fmt: skip
    # A model directory without the model points its training wrote: ICP needs --models.
    bare = tmp_path / "bare"
    shutil.copytree(workdir / "model", bare)
    (bare / checkpoints.MODEL_POINTS_FILE).unlink()
    bare_command = [*command[:4], str(bare), *command[5:]]
    refused = subprocess.run([*bare_command, "--out", str(tmp_path / "x"), "--icp", "5"], capture_output=True,
                             text=True, timeout=600, cwd=ROOT)  # fmt: skip
    assert refused.returncode == 2 and "need model_points of every object" in refused.stderr
    run = subprocess.run([*command, "--out", str(tmp_path / "icp"), "--icp", "5", "--models", str(data_dir / "models")],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    with_icp = json.loads((tmp_path / "icp" / "predictions.json").read_text())["frames"][0]["objects"]
    # The command's ICP is the in-process Predictor's with the models' points drawn the same way.
    from ctxpose_jax.inference.predictor import sample_model_points

    info = bop.load_models_info(data_dir / "models")
    points = sample_model_points({o: bop.load_model_points(data_dir / "models", o) for o in info})
    icp = Predictor.load(workdir, icp_iterations=5, model_points=points, verification=None)
    depth = np.round(frame.depth * 1000).astype(np.uint16).astype(np.float32) * np.float32(1e-3)
    expected = icp.predict(frame.rgb, depth, frame.K, [i.obj_id for i in instances])
    plain = Predictor.load(workdir, icp_iterations=0, verification=None)
    plain = plain.predict(frame.rgb, depth, frame.K, [i.obj_id for i in instances])
    assert any(d.lost is None for d in expected)
    for o, d in zip(with_icp, expected, strict=True):
        assert o["lost"] == d.lost
        if d.lost is None:
            np.testing.assert_allclose(o["R"], d.R, atol=1e-4)
            np.testing.assert_allclose(o["t"], d.t, atol=1e-5)
    assert any(d.lost is None and np.linalg.norm(d.t - p.t) > 1e-4 for d, p in zip(expected, plain, strict=True))


class _GroundTruthPredictor:
    """A test double: GT poses for some objects, lost for the others (frames recognised by their pixels)."""

    icp_iterations = 0
    verification = None
    names = {}

    def __init__(self, dataset, lose):
        self.lose, self.gt = set(lose), {}
        for group in dataset.frame_groups():
            frame, instances = dataset.frame_instances(group)
            for i in instances:
                self.gt[(frame.rgb.tobytes(), i.obj_id)] = (np.asarray(i.R), np.asarray(i.t))

    def predict_with_times(self, rgb, depth, K, object_ids, masks, iterations):
        from ctxpose_jax.inference.predictor import StageTimes

        out = []
        for o in object_ids:
            if o in self.lose:
                out.append(Detection(o, None, None, None, None, "not found by the segmenter"))
            else:
                R, t = self.gt[(rgb.tobytes(), o)]
                out.append(
                    Detection(
                        o, R, t, 1.0, None, None, np.stack([R] * (iterations + 1)), np.stack([t] * (iterations + 1))
                    )
                )
        return out, StageTimes(0.0, 0.0, 0.0, 0.0)


def test_evaluation_counts_lost_instances_as_failures(trained, tmp_path):
    dataset = bop.BopDataset(trained[1], "test")
    lost_object = dataset.instance(0)[1].obj_id
    results = predictor_accuracy.evaluate_predictor(
        _GroundTruthPredictor(dataset, [lost_object]),
        dataset,
        (0, 2),
        masks="gt",
        progress=False,
        results_csv=tmp_path / "results_bop.csv",
    )
    # The BOP results file: one row per found instance with its frame's ids, read back and scored by the BOP scorer.
    rows = bop.load_results_csv(tmp_path / "results_bop.csv")
    found = [(inst, group) for group in dataset.frame_groups() for inst in dataset.frame_instances(group)[1]]
    found = [inst for inst, _ in found if inst.obj_id != lost_object]
    assert len(rows) == len(found) > 0 and lost_object not in {r.obj_id for r in rows}
    scenes = {int(p.name) for p in (trained[1] / "test").iterdir() if p.is_dir()}
    assert {r.scene_id for r in rows} <= scenes and all(r.score == 1.0 for r in rows)
    rescored = bop_results.score_estimates(trained[1], rows)
    for o, v in rescored["objects"].items():
        assert v["add_accuracy"] == (0.0 if o == lost_object else 1.0), o
    for o, v in results["objects"].items():
        expected = 0.0 if o == lost_object else 1.0
        assert v["iterations"]["2"]["add_accuracy"] == expected, o
        assert v["iterations"]["0"]["ar_mssd"] == expected and v["iterations"]["0"]["ar_mspd"] == expected
        assert v["lost"] == (v["instances"] if o == lost_object else 0)
    assert results["lost"] == results["objects"][lost_object]["instances"] > 0
    assert results["lost_reasons"] == {"not found by the segmenter": results["lost"]}
    for name, want in (("symmetric", True), ("nonsymmetric", False)):
        expected = [0.0 if o == lost_object else 1.0 for o, v in results["objects"].items() if v["symmetric"] == want]
        assert results["mean_by_type"][name]["2"] == pytest.approx(np.mean(expected))
    # Errors are medians over the instances found: the GT poses, so zero.
    assert results["median_translation_error_m"]["2"] == pytest.approx(0.0, abs=1e-9)
    assert results["median_rotation_error_deg_nonsymmetric"]["2"] == pytest.approx(0.0, abs=0.1)


def test_evaluate_cli_on_a_checkpoint(trained, tmp_path):
    workdir, data_dir = trained
    for masks in ("gt", "predicted"):
        out = tmp_path / masks
        run = subprocess.run(
            [
                sys.executable,
                str(ROOT / "evaluate.py"),
                "--checkpoint",
                str(workdir),
                "--dataset",
                str(data_dir),
                "--masks",
                masks,
                "--iterations",
                "0",
                "2",
                "--overlays",
                "1",
                "--out",
                str(out),
                "--no-progress",
            ],
            capture_output=True,
            timeout=600,
            text=True,
        )
        assert run.returncode == 0, run.stdout + run.stderr
        results = json.loads((out / "results.json").read_text())
        assert results["iterations"] == [0, 2] and results["masks"] == masks
        assert set(results["seconds_per_frame_median"]) == {
            "segmentation",
            "preparation",
            "estimation",
            "refinement",
            "total",
        }
        assert results["instances"] == sum(v["instances"] for v in results["objects"].values()) > 0
        assert (out / "results.md").read_text().count("| mean |") == 1
        assert len(list((out / "overlays").glob("*.png"))) == 1
        assert results["verification"]["hypotheses"] == 2 and results["stages"] == ["0", "2", "2+icp"]
        assert set(results["detections"]) == {"stage", "kept", "correct", "not_in_frame", "precision", "recall"}
        if masks == "gt":
            # Every GT instance has its mask; the tiny model's poses that do not fit the depth are rejected.
            assert results["lost"] == results["lost_reasons"].get("no fit to depth", 0)
            assert results["detections"]["not_in_frame"] == 0
            assert results["seconds_per_frame_median"]["segmentation"] == 0.0


def test_evaluate_takes_the_segmenter_of_another_directory(trained, tmp_path, capsys):
    """``--segmenter DIR``: pose networks without a segmenter beside them, evaluated with a segmenter
    from elsewhere, score as the workdir holding both; without it the command says what is missing."""
    from ctxpose_jax.cli import evaluate

    workdir, data_dir = trained
    poses_only = tmp_path / "poses_only"
    shutil.copytree(workdir / "model", poses_only / "model")
    common = ["--dataset", str(data_dir), "--masks", "predicted", "--iterations", "0", "--icp", "0",
              "--hypotheses", "0", "--no-progress"]  # fmt: skip
    evaluate.main(["--checkpoint", str(workdir), "--out", str(tmp_path / "both"), *common])
    evaluate.main(["--checkpoint", str(poses_only), "--segmenter", str(workdir), "--out", str(tmp_path / "apart"),
                   *common])  # fmt: skip
    both, apart = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("both", "apart"))
    assert apart["objects"] == both["objects"] and apart["lost_reasons"] == both["lost_reasons"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(poses_only), "--out", str(tmp_path / "none"), *common])
    assert "no segmenter for --masks predicted" in capsys.readouterr().err


def test_icp_after_refinement_in_predictor_and_evaluate(trained, predictor, test_frame, tmp_path):
    from ctxpose_jax.inference.predictor import sample_model_points

    workdir, data_dir = trained
    frame, instances = test_frame
    dataset = bop.BopDataset(data_dir, "test")
    points = sample_model_points(dataset.model_vertices, 200)
    assert {v.shape for v in points.values()} == {(200, 3)}
    with pytest.raises(ValueError, match="missing"):
        predictor.with_icp(5, {o: v for o, v in points.items() if o != predictor.object_ids[0]})
    with_icp = predictor.with_icp(5, points)
    masks = {i.obj_id: i.mask for i in instances}
    plain = predictor.predict(frame.rgb, frame.depth, frame.K, masks=masks, iterations=2)
    fitted = with_icp.predict(frame.rgb, frame.depth, frame.K, masks=masks, iterations=2)
    for a, b in zip(plain, fitted, strict=True):
        if a.lost:
            continue
        assert a.rotations.shape == (3, 3, 3) and b.rotations.shape == (4, 3, 3)
        np.testing.assert_allclose(b.rotations[:3], a.rotations, atol=1e-5)
        np.testing.assert_allclose(b.R, b.rotations[-1])
    out = tmp_path / "icp"
    run = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            "--checkpoint",
            str(workdir),
            "--dataset",
            str(data_dir),
            "--masks",
            "gt",
            "--iterations",
            "0",
            "2",
            "--icp",
            "5",
            "--icp-points",
            "200",
            "--overlays",
            "0",
            "--out",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        timeout=600,
        text=True,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["stages"] == ["0", "2", "2+icp"] and results["icp_iterations"] == 5
    assert set(results["mean"]) == {"0", "2", "2+icp"}
    assert "ADD(-S), 2 it. + ICP" in (out / "results.md").read_text()


def test_evaluate_reads_the_linemod_layout(trained, predictor, tmp_path):
    from ctxpose_jax.data import linemod, readers

    counts = linemod.export_linemod(trained[1], tmp_path / "lm", split="test", test_every=2)
    dataset = readers.open_dataset(tmp_path / "lm", "test", object_ids=predictor.object_ids, min_visib_fract=0.0)
    assert isinstance(dataset, linemod.LinemodDataset) and len(dataset) > 0
    results = predictor_accuracy.evaluate_predictor(predictor, dataset, (0, 2), masks="gt", progress=False)
    # LineMOD annotates one object per frame: one frame per instance.
    assert results["frames"] == results["instances"] == len(dataset) <= sum(counts.values())
    table = tables.results_table(results)
    types = {v["symmetric"] for v in results["objects"].values()}
    # A row per object, one per object type present, then the mean.
    assert table.count("\n| ") == len(results["objects"]) + len(types) + 1
    assert "Median errors, 2 it." in table


class _LabelsOf:
    """A segmenter that returns given labels for each frame (looked up by its image)."""

    def __init__(self, dataset, relabel):
        self.labels = {}
        for group in dataset.frame_groups():
            frame, _, truth = dataset.frame_labels(group)
            self.labels[frame.rgb.tobytes()] = relabel(truth)

    def __call__(self, rgb):
        return self.labels[rgb.tobytes()]


def test_segmentation_scores_perfect_empty_and_swapped_labels(trained, tmp_path):
    dataset = bop.BopDataset(trained[1], "test")
    perfect = segmentation_accuracy.evaluate_segmentation(
        _LabelsOf(dataset, lambda t: t), dataset, picture_dir=tmp_path, pictures=2, progress=False
    )
    assert perfect["objects"] and perfect["frames"] == 2 and perfect["background_iou"] == 1.0
    for v in perfect["objects"].values():
        assert v["iou"] == v["precision"] == v["recall"] == 1.0 and v["detected"] == v["instances"]
    visible = sum(dataset.visib_fract(i) >= 0.1 for i in range(len(dataset)))
    assert perfect["instances"] == visible and perfect["mean"]["detection_rate"] == 1.0
    assert perfect["mask_ap"] == {"ap": 1.0, "ap50": 1.0, "ap75": 1.0}
    assert sorted(p.name for p in tmp_path.glob("*.png"))[-1] == "confusion.png" and len(perfect["pictures"]) == 3
    panel = cv2.imread(perfect["pictures"][0])
    frame = dataset.instance(0)[0]
    assert panel.shape[1] == 3 * frame.rgb.shape[1] and panel.shape[0] > frame.rgb.shape[0]

    empty = segmentation_accuracy.evaluate_segmentation(_LabelsOf(dataset, np.zeros_like), dataset, progress=False)
    for v in empty["objects"].values():
        assert v["iou"] == v["precision"] == v["recall"] == v["detection_rate"] == 0.0
    assert empty["mean"]["iou"] == 0.0 and 0.5 < empty["background_iou"] < 1.0
    assert empty["mask_ap"] == {"ap": 0.0, "ap50": 0.0, "ap75": 0.0}

    # The first object's pixels labelled as the second's: both lose, the others keep 1.0.
    first, second = list(perfect["objects"])[:2]
    a, b = dataset.index_of(first) + 1, dataset.index_of(second) + 1
    swapped = segmentation_accuracy.evaluate_segmentation(
        _LabelsOf(dataset, lambda t: np.where(t == a, b, t)), dataset, progress=False
    )
    assert swapped["objects"][first]["iou"] == 0.0 and swapped["objects"][first]["recall"] == 0.0
    assert swapped["objects"][second]["precision"] < 1.0 and swapped["objects"][second]["recall"] == 1.0
    assert swapped["confusion"][a][b] > 0 and swapped["confusion"][a][a] == 0
    assert swapped["mask_ap"]["ap"] < 1.0
    table = tables.segmentation_table(swapped)
    assert table.count("| mean |") == 1 and f"| {first} |" in table and "Mask AP (COCO, IoU 0.5:0.95)" in table

    # (labels, confidence) pairs are taken too.
    truth_labels = _LabelsOf(dataset, lambda t: t)
    scored = segmentation_accuracy.evaluate_segmentation(
        lambda rgb: (truth_labels(rgb), np.full(truth_labels(rgb).shape, 0.7, np.float32)), dataset, progress=False
    )
    assert scored["mask_ap"]["ap"] == 1.0 and scored["mean"] == perfect["mean"]


def test_evaluate_segmentation_on_a_split_without_depth(trained, tmp_path):
    """evaluate.py --segmentation on RGB-only frames (as LM-O's test_rgb): masks rendered
    from the GT poses, no depth read; pose evaluation of the same split names the depth."""
    workdir, data_dir = trained
    rgb_only = tmp_path / "rgb_only"
    shutil.copytree(data_dir / "models", rgb_only / "models")
    for scene in (data_dir / "test").iterdir():
        shutil.copytree(scene, rgb_only / "test_rgb" / scene.name, ignore=shutil.ignore_patterns("depth", "mask*"))
    dataset = bop.BopDataset(rgb_only, "test_rgb", render_missing_masks=True, depth_optional=True)
    with_depth = bop.BopDataset(data_dir, "test")
    for i in range(len(dataset)):
        frame, inst = dataset.instance(i)
        assert not frame.depth.any()
        given = with_depth.instance(i)[1].mask  # the generator's, occluded by unannotated clutter too
        assert np.count_nonzero(inst.mask & given) >= 0.95 * np.count_nonzero(given)
    with pytest.raises(FileNotFoundError, match="depth"):
        bop.BopDataset(rgb_only, "test_rgb", render_missing_masks=True).instance(0)

    out = tmp_path / "eval"
    command = [sys.executable, str(ROOT / "evaluate.py"), "--checkpoint", str(workdir), "--dataset", str(rgb_only)]
    command += ["--split", "test_rgb", "--overlays", "1", "--out", str(out), "--no-progress"]
    run = subprocess.run([*command, "--segmentation"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    results = json.loads((out / "segmentation.json").read_text())
    assert results["split"] == "test_rgb" and results["frames"] == 2 and results["instances"] > 0
    for v in results["objects"].values():
        assert 0.0 <= v["iou"] <= 1.0 and 0 <= v["detected"] <= v["instances"]
    assert (out / "segmentation.md").read_text().count("| mean |") == 1
    assert sorted(p.name for p in (out / "segmentation").glob("*.png"))[-1] == "confusion.png"
    # A segmenter directory alone (no pose model) scores the same.
    alone = [*command[:3], str(workdir / "segmenter"), *command[4:-3], "--out", str(tmp_path / "alone")]
    run = subprocess.run([*alone, "--segmentation"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    again = json.loads((tmp_path / "alone" / "segmentation.json").read_text())
    assert again["objects"] == results["objects"] and again["confusion"] == results["confusion"]
    assert results["one_region"] is True
    # Every region of each class (in this process: the flag's path through evaluate.main): the same
    # pixels or more labelled as each object.
    from ctxpose_jax.cli import evaluate

    every = evaluate.main([*alone[2:-1], str(tmp_path / "every"), "--segmentation", "--all-regions", "--no-progress"])
    assert every["one_region"] is False
    assert json.loads((tmp_path / "every" / "segmentation.json").read_text())["one_region"] is False
    assert np.all(np.sum(every["confusion"], axis=0)[1:] >= np.sum(results["confusion"], axis=0)[1:])
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode != 0 and "depth" in run.stderr and "missing image" in run.stderr


def test_release_stores_float16_and_predicts_like_the_workdir(trained, predictor, test_frame, tmp_path, capsys):

    from ctxpose_jax.cli import release
    from ctxpose_jax.io import checkpoints
    from ctxpose_jax.models import PoseBatch, pose_model

    workdir, _ = trained
    out = tmp_path / "released"
    notes = tmp_path / "notes.md"
    notes.write_text("Trained on **tiny** scenes only.\n")
    release.main([str(workdir), str(out), "--name", "tiny", "--notes", str(notes)])
    report = json.loads(capsys.readouterr().out)
    # Absolute: the refiner's biases, a few steps from zero, lie below float16's
    # normal range, where the change relative to their magnitude is a few 1e-3.
    assert report["sizes"]["segmenter_params"] > 0 and 0 < report["rounding"]["max_abs"] < 1e-3
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith("# tiny") and "stored in float16" in card and "| 2 |" in card and "Segmenter" in card
    assert (out / "training_config.json").is_file() and "Data `synthetic` at" in card
    assert (out / "segmenter_training_config.json").is_file() and "Segmenter: data `synthetic` at" in card
    # The symmetric and non-symmetric means are filled in (the tiny data has both types).
    assert all(row.count(" %") == 3 for row in card.splitlines() if row.startswith("| 2 |"))
    assert f"--checkpoint {out} " in card and str(workdir) not in card  # no path of the releaser's machine
    # The card's sections in order, the notes' text (no heading: the limitations) under its section.
    from ctxpose_jax.io.model_cards import CARD_SECTIONS

    headings = [line[3:] for line in card.splitlines() if line.startswith("## ")]
    assert headings == list(CARD_SECTIONS)
    assert "## Limitations\n\nTrained on **tiny** scenes only.\n\n## Use" in card
    for o in predictor.object_ids:
        kind = "symmetric" if o in predictor.symmetric_ids else "non-symmetric"
        assert f"- object {o}: {kind}, diameter " in card
    assert "## Inputs and outputs" in card and "MIT" in card
    source_bytes = sum(p.stat().st_size for p in (workdir / "model").rglob("*") if p.is_file())
    assert report["sizes"]["model_bytes"] < 0.7 * source_bytes
    # Loaded back as float32, equal to the source parameters rounded to float16.
    config, params, _ = checkpoints.load_model(out / "model")
    assert_trees_close(params, predictor.params, transform=lambda b: b.astype(np.float16).astype(b.dtype))
    # The networks compute nearly the same per-point hypotheses and labels.
    rng = np.random.default_rng(0)
    n, size = 64, 32
    batch = PoseBatch(
        rng.standard_normal((2, size, size, 3)).astype(np.float32),
        (rng.standard_normal((2, n, 3)) * 0.03 + [0, 0, 0.7]).astype(np.float32),
        rng.integers(0, size * size, (2, n)).astype(np.int32),
        np.array([0, 1], np.int32),
        np.array([False, True]),
    )
    model = pose_model(config)
    ours, theirs = model.estimate(params, batch), model.estimate(predictor.params, batch)
    for a, b in zip(ours[:3], theirs[:3], strict=True):
        assert np.max(np.abs(np.asarray(a) - np.asarray(b))) <= 1e-2 * max(1.0, float(np.max(np.abs(b))))
    released = Predictor.load(out)
    frame, _ = test_frame
    assert np.mean(released.segment(frame.rgb) == predictor.segment(frame.rgb)) > 0.99
    card = (out / "MODEL_CARD.md").read_text()
    (out / "MODEL_CARD.md").write_text("edited")
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:  # an existing release is not replaced silently
        release.main([str(workdir), str(out), "--name", "tiny", "--notes", str(notes)])
    assert stop.value.code == 2 and "exists; pass --force" in capsys.readouterr().err
    assert (out / "MODEL_CARD.md").read_text() == "edited"
    release.main([str(workdir), str(out), "--name", "tiny", "--notes", str(notes), "--force"])
    # The same card, but for the size on disk: orbax lays out its OCDBT files differently on each
    # write (a few KB in 25 MB), which can move the figure by its last digit.
    on_disk = lambda text: re.sub(r"[\d.]+ MB on disk", "MB on disk", text)
    assert on_disk((out / "MODEL_CARD.md").read_text()) == on_disk(card) and "MB on disk" in card


def test_parameters_float16_cannot_hold_are_refused_by_name(tmp_path):
    from ctxpose_jax.io import checkpoints
    from ctxpose_jax.segmentation.semantic import SegmenterConfig

    params = {"params": {"conv": {"kernel": np.full((2, 2), 1e6, np.float32)}}}
    with pytest.raises(ValueError, match=r"\['params'\]\['conv'\]\['kernel'\].*beyond float16"):
        checkpoints.save_segmenter(tmp_path / "a", SegmenterConfig(1), params, storage_dtype="float16")
    with pytest.raises(ValueError, match="storage_dtype must be one of"):
        checkpoints.save_segmenter(tmp_path / "b", SegmenterConfig(1), params, storage_dtype="bfloat16")
    checkpoints.save_segmenter(tmp_path / "c", SegmenterConfig(1), params)  # float32 holds it
    assert checkpoints.load_segmenter(tmp_path / "c")[1]["params"]["conv"]["kernel"][0, 0] == 1e6


def test_release_options_storage_segmenter_and_real_scores(trained, predictor, tmp_path, capsys):
    from ctxpose_jax.cli import release
    from ctxpose_jax.io import checkpoints

    workdir, _ = trained
    segmenter = tmp_path / "other_segmenter"
    shutil.copytree(workdir / "segmenter_snapshots" / "step_000004", segmenter)
    real = tmp_path / "real.json"
    real.write_text(json.dumps({"split": "test_rgb", "mean": {"iou": 0.25, "detection_rate": 0.5}}))
    out = tmp_path / "released32"
    release.main([str(workdir), str(out), "--storage", "float32", "--segmenter", str(segmenter),
                  "--real-segmentation", str(real)])  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert report["rounding"]["max_abs"] == 0.0
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith("# released32") and "stored in float32" in card
    assert "Segmenter, real frames (`test_rgb`): mean IoU 25.0 %, detection rate 50.0 %." in card
    # float32 storage keeps the parameters exactly; the segmenter is the one given, not the workdir's.
    _, params, _ = checkpoints.load_model(out / "model")
    assert_trees_close(params, predictor.params)
    _, seg_params, seg_meta = checkpoints.load_segmenter(out / "segmenter")
    _, snapshot_params, _ = checkpoints.load_segmenter(segmenter)
    assert seg_meta.step == 4
    assert_trees_close(seg_params, snapshot_params)


def test_a_segmenter_released_alone_is_used_with_another_directorys_pose_networks(trained, test_frame, tmp_path,
                                                                                   capsys):  # fmt: skip
    from ctxpose_jax.cli import release

    workdir, _ = trained
    source = tmp_path / "scene_segmenter"
    source.mkdir()
    shutil.copytree(workdir / "segmenter", source / "segmenter")
    shutil.copy(workdir / "segmenter_config.json", source)
    results = json.loads((workdir / "segmenter_results.json").read_text())
    results["real"] = {**results, "frames": 2}
    results["real_frames"] = {"root": "my/scene", "share": 0.75, "train": [["train_real", 1, 4], ["train_real", 1, 9]],
                              "test": [["train_real", 1, 30]]}  # fmt: skip
    (source / "segmenter_results.json").write_text(json.dumps(results))
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"frames": 7, "mean": {"iou": 0.25, "detection_rate": 0.5},
                                 "mask_ap": {"ap": 0.1, "ap50": 0.3}}))  # fmt: skip
    out = tmp_path / "released_segmenter"
    release.main([str(source), str(out), "--segmenter-only", "--real-segmentation", str(other),
                  "--real-label", "later frames"])  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert sorted(p.name for p in out.iterdir()) == ["MODEL_CARD.md", "segmenter", "segmenter_results.json",
                                                     "segmenter_training_config.json"]  # fmt: skip
    assert report["sizes"]["total_bytes"] < 1.1 * report["sizes"]["segmenter_bytes"] + 20_000
    card = (out / "MODEL_CARD.md").read_text()
    assert (
        "`train_real/000001` images 4, 9" in card
        and "Held out (never trained on): `train_real/000001` images 30" in card
    )
    assert "| later frames | 7 | 25.0 % | 50.0 % | 10.0 (AP50 30.0) |" in card and "75.0 % of each batch" in card
    assert f"--segmenter {out}" in card
    # The pose networks of one directory, the segmenter of the other: the labels are the released segmenter's.
    frame, _ = test_frame
    combined = Predictor.load(workdir, segmenter=out, icp_iterations=0, verification=None)
    _, seg_params, _ = checkpoints.load_segmenter(out / "segmenter")
    _, trained_params, _ = checkpoints.load_segmenter(workdir / "segmenter")
    assert_trees_close(seg_params, trained_params, transform=lambda x: np.asarray(x, np.float16).astype(np.float32))
    assert combined.segment(frame.rgb).shape == frame.rgb.shape[:2]
    with pytest.raises(SystemExit):
        release.main([str(source), str(tmp_path / "x"), "--segmenter-only", "--segmenter", str(source)])
    with pytest.raises(SystemExit):  # a directory without a segmenter: one line naming it
        release.main([str(tmp_path), str(tmp_path / "y"), "--segmenter-only"])
    assert str(tmp_path) in capsys.readouterr().err
    other.write_text("{}")
    with pytest.raises(SystemExit):
        release.main([str(source), str(tmp_path / "z"), "--segmenter-only", "--real-segmentation", str(other)])
    assert "not a segmentation result" in capsys.readouterr().err
