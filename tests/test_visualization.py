"""The pose overlay: each estimate's box, axes, mask outline and label in its colour, the ground
truth in white, the lost objects listed, a legend."""

from typing import NamedTuple

import numpy as np

from ctxpose_jax.utils import visualization

K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])


class _Detection(NamedTuple):
    obj_id: int
    R: np.ndarray | None
    t: np.ndarray | None
    score: float | None
    lost: str | None
    mask: np.ndarray | None


def _frame():
    rgb = np.full((240, 320, 3), 60, np.uint8)
    mask = np.zeros((240, 320), bool)
    mask[150:190, 240:300] = True
    found = _Detection(5, np.eye(3), np.array([0.0, 0.0, 1.0]), 0.83, None, mask)
    lost = _Detection(9, None, None, None, "no fit to depth (score 0.10 < 0.2)", None)
    extents = {5: np.array([[-0.02, -0.02, -0.02], [0.02, 0.02, 0.02]]), 9: np.array([[-0.02] * 3, [0.02] * 3])}
    return rgb, [found, lost], extents


def test_the_overlay_draws_the_mask_outline_the_ground_truth_and_the_lost_objects():
    rgb, detections, extents = _frame()
    plain = visualization.pose_overlay(rgb, K, detections, extents, {5: 0.1, 9: 0.1}, {5: "can", 9: "duck"})
    assert plain.shape == rgb.shape and plain.dtype == np.uint8
    colour = np.array(visualization.PALETTE[0])
    outline = np.zeros(rgb.shape[:2], bool)
    outline[150, 240:300] = outline[189, 240:300] = outline[150:190, 240] = outline[150:190, 299] = True
    on_outline = np.abs(plain[outline].astype(int) - colour).sum(1) < 60
    assert on_outline.mean() > 0.8  # the mask's edge in the estimate's colour
    assert (plain[160:180, 250:290] == rgb[160:180, 250:290]).all()  # inside the mask: untouched
    assert (plain[8:24, 8:150] != 60).any()  # the lost duck's line in the top-left corner
    with_truth = visualization.pose_overlay(
        rgb, K, detections, extents, {5: 0.1, 9: 0.1}, {5: "can"}, [(5, np.eye(3), np.array([-0.06, 0.0, 1.0]))]
    )
    # The ground truth 6 cm to the left: a white box around column 160 - 30 = 130.
    bright = lambda image: (image[100:140, 115:146] > 160).all(-1)
    assert bright(with_truth).sum() > 20 and not bright(plain).any()
