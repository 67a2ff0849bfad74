"""The released model ``models/lmo8_renders`` on a fresh clone: it loads, is small, and
estimates the poses of a synthetic frame it never saw.

The frame (``tests/data/lmo8_synth_frame``, its README says where it comes from) is
the first of the held-out scenes of the data the release was trained on. The
thresholds are below what the release reaches on it (the comment beside them), so
that a broken loader, a changed pre-processing or a wrong storage precision fails
while the last bits of another CPU's arithmetic do not.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from ctxpose_jax.data import dataset
from ctxpose_jax.evaluation import metrics
from ctxpose_jax.inference.predictor import Predictor
from ctxpose_jax.io import checkpoints
from ctxpose_jax.io.frames import read_camera
from ctxpose_jax.segmentation import depth_parts

ROOT = pathlib.Path(__file__).resolve().parents[1]
RELEASE = ROOT / "models" / "lmo8_renders"
FRAME = ROOT / "tests" / "data" / "lmo8_synth_frame"
SYMMETRIC = {10, 11}  # eggbox and glue, as the release's metadata says (checked below)
# What the release reaches on the frame (2026-12-24/25, 2 iterations, verified hypotheses, ICP 60 on
# the 2,000 model points it ships): the driller segmented with IoU 0.77 (can 0.12, eggbox 0.04, cat
# and holepuncher 0); with GT masks cat, driller, eggbox and holepuncher within 0.1-0.6 cm (cat,
# driller and eggbox within 3 degrees, the holepuncher turned end for end), the can's best hypothesis
# 89 degrees off and rejected (fit score 0.18); with its own masks the driller within 1.1 cm, can and
# eggbox rejected, cat and holepuncher kept with ADD 19 and 36 cm (from the depth-smooth parts of poor masks).
MIN_SEGMENTED = 1  # objects with mask IoU >= 0.5
GT_MASKS = (0.025, 4, 1)  # translation bound (m), objects within it, non-symmetric within 15 degrees
PREDICTED_MASKS = (0.03, 1, 0)


def read_frame():
    import cv2

    rgb = dataset.read_image(FRAME / "rgb.png", cv2.IMREAD_COLOR)[..., ::-1].copy()
    K, depth_scale = read_camera(FRAME / "camera.json")
    depth = dataset.read_depth(FRAME / "depth.png", depth_scale, rgb.shape[:2])
    gt = json.loads((FRAME / "gt.json").read_text())
    masks = {g["obj_id"]: dataset.read_image(FRAME / f"mask_visib_obj_{g['obj_id']:06d}.png", 0) > 0 for g in gt}
    return rgb, depth, K, gt, masks


@pytest.fixture(scope="module")
def predictor():
    return Predictor.load(RELEASE)


def test_release_is_small_float16_and_says_how_it_was_made():
    # "At most about 25 MB": float16 is 2 bytes a parameter, 26.4 MB for these 14.3 M.
    total = sum(p.stat().st_size for p in RELEASE.rglob("*") if p.is_file())
    assert total <= 26.5e6, f"{RELEASE} is {total / 1e6:.1f} MB"
    for part, info in (("model", "model.json"), ("segmenter", "segmenter.json")):
        assert json.loads((RELEASE / part / info).read_text())["storage_dtype"] == "float16"
    card = (RELEASE / "MODEL_CARD.md").read_text()
    for section in ("## Training data", "## Evaluation", "## Limitations", "## Licences"):
        assert section in card
    assert "(ape)" in card and "(holepuncher)" in card  # the objects by name
    assert json.loads((RELEASE / "training_config.json").read_text())["data"]["synth_appearance"] == "randomised"


def test_release_loads_as_float32_with_the_lmo_objects(predictor):
    _, params, _ = checkpoints.load_model(RELEASE / "model")
    assert {np.asarray(leaf).dtype for leaf in jax.tree.leaves(params)} == {np.dtype(np.float32)}
    assert predictor.object_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert predictor.symmetric_ids == SYMMETRIC
    assert predictor.segmenter is not None


def test_release_segments_the_held_out_frame(predictor):
    rgb, _, _, _, masks = read_frame()
    labels = predictor.segment(rgb)
    assert labels.shape == rgb.shape[:2] and labels.dtype == np.int32
    ious = {}
    for o, truth in masks.items():
        predicted = labels == predictor.object_ids.index(o) + 1
        ious[o] = (predicted & truth).sum() / max((predicted | truth).sum(), 1)
    found = [o for o, iou in ious.items() if iou >= 0.5]
    assert len(found) >= MIN_SEGMENTED, ious
    absent = set(predictor.object_ids) - set(masks)
    stray = sum(int((labels == predictor.object_ids.index(o) + 1).sum()) for o in absent)
    assert stray < 0.01 * labels.size, f"{stray} pixels labelled as objects that are not in the frame"


@pytest.mark.slow
def test_release_estimates_poses_with_gt_and_predicted_masks(predictor):
    rgb, depth, K, gt, masks = read_frame()
    truth = {g["obj_id"]: (np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"]) * 1e-3) for g in gt}
    points = checkpoints.load_model_points(RELEASE / "model")
    unfiltered = predictor.replace(verification=predictor.verification._replace(min_score=0.0))
    for given, (bound, min_t, min_r) in ((masks, GT_MASKS), (None, PREDICTED_MASKS)):
        detections = predictor.predict(rgb, depth, K, object_ids=sorted(truth), masks=given)
        assert [d.obj_id for d in detections] == sorted(truth)
        close_t, close_r = 0, 0
        for d in detections:
            assert d.score is not None and 0.0 <= d.score <= 1.0, d
            if d.lost is not None:
                assert d.lost.startswith("no fit to depth") and d.score < predictor.verification.min_score, d.lost
                continue
            R, t = truth[d.obj_id]
            assert np.allclose(d.R @ d.R.T, np.eye(3), atol=1e-4)
            close_t += np.linalg.norm(d.t - t) < bound
            close_r += d.obj_id not in SYMMETRIC and float(metrics.rotation_error(d.R, R)) < 15.0
        assert close_t >= min_t and close_r >= min_r, (given is None, close_t, close_r)
        # With GT masks what verification rejected were wrong poses (ADD(-S) over 0.1 d): the same
        # hypotheses, none rejected. (Not so with the segmenter's masks: a mask that misses most of
        # its object lowers a right pose's silhouette term.)
        every = unfiltered.predict(rgb, depth, K, object_ids=sorted(truth), masks=given)
        for d, kept in zip(detections, every, strict=True):
            assert kept.lost is None and kept.score == pytest.approx(d.score, abs=1e-6)
            if d.lost is not None and given is not None:
                error = metrics.adds if d.obj_id in SYMMETRIC else metrics.add
                R, t = truth[d.obj_id]
                distance = float(error(kept.R, kept.t, R, t, points[d.obj_id]))
                assert distance > 0.1 * predictor.diameters[d.obj_id], (d.obj_id, d.score, distance)


def _spilled(mask, depth, width=8, behind=0.05):
    """``mask`` grown by ``width`` pixels over what lies at least ``behind`` metres behind it: the
    spill of a segmenter's mask onto the background."""
    import cv2

    ring = cv2.dilate(mask.astype(np.uint8), np.ones((2 * width + 1,) * 2, np.uint8)) > 0
    surface = np.median(depth[mask & (depth > 0)])
    return mask | (ring & (depth > surface + behind))


@pytest.mark.slow
def test_a_segmenters_spilled_region_is_also_tried_as_its_depth_smooth_part(predictor, monkeypatch):
    """The driller's visible mask spilled over the background behind it, given as the segmenter's
    labels: the predictor also tries the region's largest depth-smooth part (the driller without
    the spill), keeps the better-fitting pose, whose mask is that part, and the pose is right;
    given masks, or a step of 0, use the region alone."""
    rgb, depth, K, gt, masks = read_frame()
    truth = {g["obj_id"]: (np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"]) * 1e-3) for g in gt}
    spilled = _spilled(masks[8], depth)
    spill = spilled & ~masks[8]
    assert spill.sum() > 0.2 * masks[8].sum()
    labels = np.where(spilled, predictor.object_ids.index(8) + 1, 0).astype(np.int32)
    step = predictor.verification.region_depth_step
    assert step > 0  # on by default
    alone = predictor.replace(verification=predictor.verification._replace(region_depth_step=0.0))
    for p in (predictor, alone):
        monkeypatch.setattr(p, "_label", lambda image: labels)
    (d,) = predictor.predict(rgb, depth, K, object_ids=[8])
    (whole,) = alone.predict(rgb, depth, K, object_ids=[8])
    assert whole.score is not None and d.score is not None and d.score > whole.score
    assert d.lost is None and not (d.mask & spill).any() and (d.mask & masks[8]).sum() > 0.8 * masks[8].sum()
    assert np.array_equal(whole.mask, spilled)
    R, t = truth[8]
    points = checkpoints.load_model_points(RELEASE / "model")
    assert float(metrics.add(d.R, d.t, R, t, points[8])) < 0.1 * predictor.diameters[8]
    # Given masks are the caller's: used as they are.
    (given,) = predictor.predict(rgb, depth, K, object_ids=[8], masks={8: spilled})
    assert np.array_equal(given.mask, spilled)
    smooth = depth_parts.largest_smooth_part(masks[5], depth, step)  # a region without a step to cut
    regions = {8: (spilled, (0, 0, 1, 1)), 5: (smooth, (0, 0, 1, 1)), 6: "not found by the segmenter"}
    tried = [(o, is_part) for o, _, is_part in predictor._candidates(regions, depth, segmented=True)]
    assert tried == [(8, False), (8, True), (5, False), (6, False)]
    assert [is_part for *_, is_part in predictor._candidates(regions, depth, segmented=False)] == [False] * 3


@pytest.mark.slow
def test_predict_command_runs_on_the_release(tmp_path, predictor):
    out = tmp_path / "out"
    command = [
        sys.executable,
        "-m",
        "ctxpose_jax.cli.predict",
        "--checkpoint",
        str(RELEASE),
        "--rgb",
        str(FRAME / "rgb.png"),
        "--depth",
        str(FRAME / "depth.png"),
        "--camera",
        str(FRAME / "camera.json"),
        "--out",
        str(out),
    ]
    subprocess.run(command, check=True, cwd=ROOT, capture_output=True, timeout=600)
    predictions = json.loads((out / "predictions.json").read_text())
    assert (out / "overlay.png").is_file()
    found = [o for o in predictions["frames"][0]["objects"] if o["lost"] is None]
    assert found and all(np.shape(o["R"]) == (3, 3) and len(o["t"]) == 3 for o in found)
    # The command's poses are the in-process Predictor's on the same frame.
    rgb, depth, K, _, _ = read_frame()
    expected = predictor.predict(rgb, depth, K)
    assert [o["obj_id"] for o in predictions["frames"][0]["objects"]] == [d.obj_id for d in expected]
    for o, d in zip(predictions["frames"][0]["objects"], expected, strict=True):
        assert o["lost"] == d.lost
        if d.lost is None:
            np.testing.assert_allclose(o["R"], d.R, atol=1e-4)
            np.testing.assert_allclose(o["t"], d.t, atol=1e-5)


@pytest.mark.slow
def test_predict_command_reads_a_bop_scene_with_its_masks(tmp_path, predictor, capsys):
    """``--scene DIR --image-id N --masks DIR/mask_visib``: the frame laid out as a BOP scene (image 7 of a
    ``scene_camera.json`` of two images), its visible masks as ``mask_visib`` files, the poses those of the
    in-process Predictor given the same masks, and the BOP results file holding them with the scene's ids."""
    import shutil

    import cv2

    from ctxpose_jax.cli import predict
    from ctxpose_jax.data import bop

    rgb, depth, K, _, masks = read_frame()
    scene = tmp_path / "000042"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    shutil.copy(FRAME / "rgb.png", scene / "rgb" / "000007.png")
    shutil.copy(FRAME / "depth.png", scene / "depth" / "000007.png")
    camera = json.loads((FRAME / "camera.json").read_text())
    (scene / "scene_camera.json").write_text(json.dumps({"3": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}, "7": camera}))
    entries = [{"obj_id": o, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 1000]} for o in masks]
    (scene / "scene_gt.json").write_text(json.dumps({"7": entries}))
    for k, o in enumerate(masks):
        cv2.imwrite(str(scene / "mask_visib" / f"000007_{k:06d}.png"), masks[o].astype(np.uint8) * 255)
    out = tmp_path / "out"
    predict.main(["--checkpoint", str(RELEASE), "--scene", str(scene), "--image-id", "7",
                  "--masks", str(scene / "mask_visib"), "--out", str(out)])  # fmt: skip
    capsys.readouterr()
    predictions = json.loads((out / "predictions.json").read_text())
    expected = predictor.predict(rgb, depth, K, masks=masks)
    assert (predictions["frames"][0]["scene_id"], predictions["frames"][0]["im_id"]) == (42, 7)
    assert [o["obj_id"] for o in predictions["frames"][0]["objects"]] == [d.obj_id for d in expected] == sorted(masks)
    found = [d for d in expected if d.lost is None]
    assert len(found) >= 4
    for o, d in zip(predictions["frames"][0]["objects"], expected, strict=True):
        assert o["lost"] == d.lost
        if d.lost is None:
            np.testing.assert_allclose(o["R"], d.R, atol=1e-4)
            np.testing.assert_allclose(o["t"], d.t, atol=1e-5)
    rows = bop.load_results_csv(out / "results_bop.csv")
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(42, 7, d.obj_id) for d in found]
    for r, d in zip(rows, found, strict=True):
        np.testing.assert_allclose(r.t, d.t, atol=1e-6)


@pytest.mark.slow
def test_predict_command_writes_one_bop_results_file_for_a_scene_without_ground_truth(tmp_path, predictor, capsys):
    """``--scene DIR --targets test_targets_bop19.json``: a BOP scene of only ``rgb/``, ``depth/`` and
    ``scene_camera.json`` (images 7 and 9 the shipped frame, image 11 without its depth), the images and
    objects the targets name through networks compiled once, one results file for all of them with the
    in-process Predictor's poses, and the unusable image reported and counted (exit code 1)."""
    import shutil

    from ctxpose_jax.cli import predict
    from ctxpose_jax.data import bop

    rgb, depth, K, gt, _ = read_frame()
    present = sorted(g["obj_id"] for g in gt)
    scene = tmp_path / "000042"
    for sub in ("rgb", "depth"):
        (scene / sub).mkdir(parents=True)
    camera = json.loads((FRAME / "camera.json").read_text())
    for image_id in (7, 9, 11):
        shutil.copy(FRAME / "rgb.png", scene / "rgb" / f"{image_id:06d}.png")
        if image_id != 11:
            shutil.copy(FRAME / "depth.png", scene / "depth" / f"{image_id:06d}.png")
    (scene / "scene_camera.json").write_text(json.dumps({str(i): camera for i in (7, 9, 11, 13)}))
    wanted = {7: [5, 8], 9: present, 11: [5]}  # image 13 is not a target
    targets = [{"scene_id": 42, "im_id": i, "obj_id": o, "inst_count": 1} for i, objs in wanted.items() for o in objs]
    (tmp_path / "test_targets_bop19.json").write_text(json.dumps(targets))
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        predict.main(["--checkpoint", str(RELEASE), "--scene", str(scene), "--out", str(out),
                      "--targets", str(tmp_path / "test_targets_bop19.json")])  # fmt: skip
    assert stop.value.code == 1
    assert "1 of 3 frames could not be used" in capsys.readouterr().out
    predictions = json.loads((out / "predictions.json").read_text())
    assert [(f["scene_id"], f["im_id"]) for f in predictions["frames"]] == [(42, 7), (42, 9)]
    [failed] = predictions["failed_frames"]
    assert failed["im_id"] == 11 and "depth/000011.png" in failed["error"]
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000042_000007.png", "000042_000009.png"]
    rows = bop.load_results_csv(out / "results_bop.csv")
    for image_id in (7, 9):
        expected = [d for d in predictor.predict(rgb, depth, K, wanted[image_id]) if d.lost is None]
        got = [r for r in rows if r.im_id == image_id]
        assert [r.obj_id for r in got] == [d.obj_id for d in expected]
        for r, d in zip(got, expected, strict=True):
            assert r.scene_id == 42 and r.score == pytest.approx(d.score, abs=1e-6) and r.time > 0
            np.testing.assert_allclose(r.R, d.R, atol=1e-4)
            np.testing.assert_allclose(r.t, d.t, atol=1e-5)
    assert {r.im_id for r in rows} <= {7, 9} and any(r.im_id == 9 for r in rows)
    assert all(f["seconds"] > 0 for f in predictions["frames"])
