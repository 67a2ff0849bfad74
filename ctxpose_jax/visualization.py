"""Overlay pictures of poses: projected 3D bounding boxes and axes on the colour image.

Host-side drawing with OpenCV (numpy in, uint8 RGB out). Poses map model to
camera (``x_cam = R x_model + t``, metres); ``K`` is an OpenCV pinhole matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

__all__ = ["PALETTE", "PoseDrawing", "box_extents", "box_corners", "draw_poses", "mask_tint"]

PALETTE = [
    (255, 160, 0),
    (0, 200, 255),
    (255, 60, 200),
    (120, 255, 60),
    (255, 255, 0),
    (160, 100, 255),
    (0, 255, 160),
    (255, 100, 100),
]  #: RGB colours of successive estimates
_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


class PoseDrawing(NamedTuple):
    R: np.ndarray  #: (3, 3)
    t: np.ndarray  #: (3,) metres
    colour: tuple  #: RGB 0..255
    label: str = ""
    extents: np.ndarray | None = None  #: (2, 3) model-frame box min and max corners, metres
    axis_length: float = 0.05  #: metres
    thickness: int = 2


def box_extents(points: np.ndarray) -> np.ndarray:
    """``(2, 3)`` model-frame box ``[min, max]`` of ``(N, 3)`` points."""
    points = np.asarray(points)
    return np.stack([points.min(0), points.max(0)])


def box_corners(extents: np.ndarray) -> np.ndarray:
    """``(8, 3)`` corners of the box ``extents = [min, max]`` (bit k of the index picks max on axis 2 - k)."""
    lo, hi = np.asarray(extents, np.float64)
    return np.array([[(hi if i & 4 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 1 else lo)[2]] for i in range(8)])


def _project(K, points_cam):
    z = np.maximum(points_cam[:, 2:3], 1e-6)
    uv = points_cam[:, :2] / z * np.diag(K)[:2] + K[:2, 2]
    return np.round(uv).astype(np.int64)


def mask_tint(image: np.ndarray, mask: np.ndarray, colour, alpha: float = 0.35) -> np.ndarray:
    """``image`` with ``mask`` pixels blended towards ``colour``."""
    out = image.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * np.asarray(colour, np.float32)
    return out.astype(np.uint8)


def draw_poses(rgb: np.ndarray, K: np.ndarray, drawings: Sequence[PoseDrawing]) -> np.ndarray:
    """A copy of ``rgb`` with each pose's box (when ``extents`` is known) and its
    x / y / z axes (red / green / blue) drawn, and its label at the origin."""
    image = np.ascontiguousarray(rgb.copy())
    K = np.asarray(K, np.float64)
    for d in drawings:
        R, t = np.asarray(d.R, np.float64), np.asarray(d.t, np.float64)
        if t[2] <= 0:
            continue
        if d.extents is not None:
            uv = _project(K, box_corners(d.extents) @ R.T + t)
            for a, b in _EDGES:
                cv2.line(image, tuple(map(int, uv[a])), tuple(map(int, uv[b])), d.colour, d.thickness, cv2.LINE_AA)
        axes = np.vstack([np.zeros(3), np.eye(3) * d.axis_length]) @ R.T + t
        uv = _project(K, axes)
        for k, c in enumerate([(230, 40, 40), (40, 200, 40), (40, 80, 240)]):
            cv2.line(image, tuple(map(int, uv[0])), tuple(map(int, uv[k + 1])), c, d.thickness, cv2.LINE_AA)
        if d.label:
            cv2.putText(
                image,
                d.label,
                (int(uv[0][0]) + 4, int(uv[0][1]) - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                d.colour,
                1,
                cv2.LINE_AA,
            )
    return image
