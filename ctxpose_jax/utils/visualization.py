"""Overlay pictures: poses (projected 3D bounding boxes and axes on the colour
image) and segmentations (label tints, error maps, confusion matrices).

Host-side drawing with OpenCV (numpy in, uint8 RGB out). Poses map model to
camera (``x_cam = R x_model + t``, metres); ``K`` is an OpenCV pinhole matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

__all__ = [
    "PALETTE",
    "PoseDrawing",
    "box_extents",
    "box_corners",
    "draw_poses",
    "pose_overlay",
    "mask_tint",
    "segmentation_panel",
    "confusion_picture",
]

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


def _text(image, text, origin, colour, scale=0.42):
    """``text`` on a dark box, readable on any background."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = origin
    cv2.rectangle(image, (x - 2, y - h - 3), (x + w + 2, y + base), (0, 0, 0), cv2.FILLED)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


#: RGB colour of the ground-truth boxes of :func:`pose_overlay`
GROUND_TRUTH_COLOUR = (255, 255, 255)


def pose_overlay(rgb, K, detections, extents: dict, diameters: dict, names: dict | None = None,
                 ground_truth: Sequence[tuple] = ()) -> np.ndarray:  # fmt: skip
    """The frame with each estimated pose's box and axes in its own colour, the outline of the
    mask it came from in the same colour and a label ``name score``; ``ground_truth``
    ``(obj_id, R, t)`` boxes in thin white; the lost objects and a legend in the corners.

    ``detections`` are :class:`ctxpose_jax.inference.predictor.Detection` (any object with
    ``obj_id``, ``R``, ``t``, ``score``, ``lost``, ``mask``); ``extents`` and ``diameters`` map
    object ids to the model's box (:func:`box_extents`, metres) and diameter; ``names`` to the
    objects' names (default: ``object N``)."""
    names = names or {}

    def name(o):
        return names.get(o, f"object {o}")

    image = np.ascontiguousarray(np.asarray(rgb, np.uint8).copy())
    for k, d in enumerate(detections):
        if d.lost is None and d.mask is not None:
            contours, _ = cv2.findContours(np.asarray(d.mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(image, contours, -1, PALETTE[k % len(PALETTE)], 1, cv2.LINE_AA)
    drawings = [PoseDrawing(R, t, GROUND_TRUTH_COLOUR, "", extents.get(o), 0.0, 1) for o, R, t in ground_truth]
    for k, d in enumerate(detections):
        if d.lost is None:
            drawings.append(PoseDrawing(d.R, d.t, PALETTE[k % len(PALETTE)], "", extents.get(d.obj_id),
                                        0.5 * diameters.get(d.obj_id, 0.1)))  # fmt: skip
    image = draw_poses(image, K, drawings)
    for k, d in enumerate(detections):
        if d.lost is None and d.t[2] > 0:
            u, v = _project(np.asarray(K, np.float64), np.asarray(d.t, np.float64)[None])[0]
            label = name(d.obj_id) + ("" if d.score is None else f" {d.score:.2f}")
            _text(image, label, (int(u) + 4, int(v) - 4), PALETTE[k % len(PALETTE)])
    lost = [f"lost {name(d.obj_id)}: {d.lost}" for d in detections if d.lost is not None]
    for k, line in enumerate(lost):
        _text(image, line, (8, 18 + 18 * k), (255, 255, 255))
    legend = ["thick box, axes, outline: estimate and its mask (name, fit score)"]
    if len(ground_truth):
        legend.append("thin white box: ground truth")
    for k, line in enumerate(reversed(legend)):
        _text(image, line, (8, image.shape[0] - 10 - 18 * k), (255, 255, 255), 0.4)
    return image


#: RGB colours of the segmentation error map: an object pixel labelled with its
#: class, with another object's, object labelled on background, object pixel missed
ERROR_COLOURS = {"correct": (0, 200, 0), "other object": (255, 220, 0), "false": (230, 0, 0), "missed": (0, 90, 255)}


def _label_tint(rgb: np.ndarray, labels: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    out = rgb.copy()
    for k in range(1, int(labels.max(initial=0)) + 1):
        out = mask_tint(out, labels == k, PALETTE[(k - 1) % len(PALETTE)], alpha)
    return out


def _caption(image: np.ndarray, text: str) -> np.ndarray:
    image = np.ascontiguousarray(image)
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def segmentation_panel(rgb: np.ndarray, truth: np.ndarray, predicted: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """One row of three pictures of an ``(H, W, 3)`` uint8 image: the true labels, the
    predicted ones (class ``k`` tinted ``PALETTE[k - 1]``, named in a legend) and the
    error map (:data:`ERROR_COLOURS` over the grey image). ``names[k]`` names class
    ``k`` (0: background). Returns uint8 RGB ``(H + legend, 3 W, 3)``."""
    if truth.shape != predicted.shape or truth.shape != rgb.shape[:2]:
        raise ValueError(f"image {rgb.shape}, true labels {truth.shape} and predicted {predicted.shape} differ")
    grey = np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    errors = grey.copy()
    on_object, predicted_object = truth > 0, predicted > 0
    for name, mask in (
        ("correct", on_object & (predicted == truth)),
        ("other object", on_object & predicted_object & (predicted != truth)),
        ("false", ~on_object & predicted_object),
        ("missed", on_object & ~predicted_object),
    ):
        errors = mask_tint(errors, mask, ERROR_COLOURS[name], 0.75)
    row = np.concatenate(
        [
            _caption(_label_tint(rgb, truth), "ground truth"),
            _caption(_label_tint(rgb, predicted), "predicted"),
            _caption(errors, "errors"),
        ],
        axis=1,
    )
    legend = np.full((28, row.shape[1], 3), 255, np.uint8)
    x = 6
    entries = [(names[k], PALETTE[(k - 1) % len(PALETTE)]) for k in range(1, len(names))]
    for text, colour in entries + list(ERROR_COLOURS.items()):
        cv2.rectangle(legend, (x, 8), (x + 12, 20), tuple(int(c) for c in colour), -1)
        cv2.putText(legend, text, (x + 16, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 24 + 8 * len(text)
    return np.concatenate([row, legend], axis=0)


def confusion_picture(confusion: np.ndarray, names: Sequence[str], cell: int = 44) -> np.ndarray:
    """A ``(C, C)`` pixel confusion matrix (rows the true class, columns the predicted
    one) drawn as a heat map of each row's fractions, with the percentages written
    in. Returns uint8 RGB."""
    confusion = np.asarray(confusion, np.float64)
    if confusion.ndim != 2 or confusion.shape[0] != confusion.shape[1] or confusion.shape[0] != len(names):
        raise ValueError(f"confusion {confusion.shape} must be square with one row per name ({len(names)})")
    rows = confusion / np.maximum(confusion.sum(1, keepdims=True), 1)
    margin, c = 110, len(names)
    image = np.full((margin + c * cell + 10, margin + c * cell + 10, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(c):
        y = margin + i * cell
        cv2.putText(image, names[i], (6, y + cell // 2 + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x = margin + i * cell
        cv2.putText(image, names[i][:6], (x + 2, margin - 10), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for j in range(c):
            x = margin + j * cell
            shade = int(round(255 * (1 - rows[i, j])))
            cv2.rectangle(image, (x, y), (x + cell - 1, y + cell - 1), (shade, shade, 255), -1)
            text = f"{100 * rows[i, j]:.0f}"
            cv2.putText(image, text, (x + 6, y + cell // 2 + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "true \\ predicted (% of each row)", (6, 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return image
