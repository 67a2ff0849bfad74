"""The scene-2 segmenter ``models/lmo8_scene2`` on a fresh clone: it is small, says which
real frames it was trained on, loads beside the pose networks of ``models/lmo8_renders`` and
segments the real frame it never saw (``tests/data/lmo_scene2_frame``, its README says
where it comes from) far better than the renders-only segmenter.

The thresholds are below what it reaches on the frame (the comment beside them), so that a
broken loader or a changed pre-processing fails while another CPU's rounding does not.
"""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import pytest
from trees import assert_trees_close

from ctxpose_jax.data import dataset
from ctxpose_jax.inference.predictor import Predictor

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENE = ROOT / "models" / "lmo8_scene2"
POSE = ROOT / "models" / "lmo8_renders"
FRAME = ROOT / "tests" / "data" / "lmo_scene2_frame"
# What the segmenters reach on the frame (2026-12-24, the float16 release and its float32 workdir alike):
# the scene's mean IoU 0.61 over the 8 objects, 7 found (can 0.78, cat 0.71, driller 0.70, duck 0.80,
# eggbox 0.66, glue 0.52, holepuncher 0.71; the ape, 20 % visible, missed); the renders-only
# segmenter of models/lmo8_renders 0.43, 5 found.
MIN_MEAN_IOU = 0.55
MIN_FOUND = 6  # objects with IoU >= 0.5
MARGIN = 0.1  # the scene segmenter's mean IoU above the renders-only one's


def _frame():
    rgb = dataset.read_image(FRAME / "rgb.png", cv2.IMREAD_COLOR)[..., ::-1].copy()
    gt = json.loads((FRAME / "gt.json").read_text())
    masks = {g["obj_id"]: dataset.read_image(FRAME / f"mask_visib_obj_{g['obj_id']:06d}.png", 0) > 0 for g in gt}
    return rgb, masks


def _ious(predictor, rgb, masks):
    labels = predictor.segment(rgb)
    assert labels.shape == rgb.shape[:2] and labels.dtype == np.int32
    ious = {}
    for o, truth in masks.items():
        predicted = labels == predictor.object_ids.index(o) + 1
        ious[o] = float((predicted & truth).sum() / max((predicted | truth).sum(), 1))
    return ious


@pytest.fixture(scope="module")
def scene_predictor():
    return Predictor.load(POSE, segmenter=SCENE)


def test_the_scene_segmenter_is_small_and_its_card_names_its_frames():
    total = sum(p.stat().st_size for p in SCENE.rglob("*") if p.is_file())
    assert total <= 5e6, f"{SCENE} is {total / 1e6:.1f} MB"
    assert not (SCENE / "model").exists()  # the pose networks are models/lmo8_renders's
    assert json.loads((SCENE / "segmenter" / "segmenter.json").read_text())["storage_dtype"] == "float16"
    card = (SCENE / "MODEL_CARD.md").read_text()
    results = json.loads((SCENE / "segmenter_results.json").read_text())
    trained = {tuple(f) for f in results["real_frames"]["train"]}
    assert len(trained) == 39 and ("test_rgb", 2, 3) not in trained
    assert results["real_frames"]["test"] == [["test_rgb", 2, 3]]
    assert "Held out (never trained on): `test_rgb/000002` images 3." in card
    assert "not BOP" in card and "synthetic-only" in card


def test_it_segments_the_real_frame_it_never_saw(scene_predictor):
    rgb, masks = _frame()
    scene = _ious(scene_predictor, rgb, masks)
    assert np.mean(list(scene.values())) >= MIN_MEAN_IOU, scene
    assert sum(iou >= 0.5 for iou in scene.values()) >= MIN_FOUND, scene
    release = Predictor.load(POSE, verification=None)
    renders_only = _ious(release, rgb, masks)
    assert np.mean(list(scene.values())) >= np.mean(list(renders_only.values())) + MARGIN, (scene, renders_only)
    # The pose networks are the release's either way.
    assert scene_predictor.object_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert_trees_close(scene_predictor.params, release.params)
