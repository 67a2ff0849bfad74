"""A segmented region split where the depth jumps: the parts of a mask whose surface is smooth.

A segmenter's mask that spills over its object's outline takes in pixels of the surfaces
next to it: the table or wall behind, a neighbour in front. Seen in the depth, the spill is
usually separated from the object by a step (a surface of another distance), so the mask
split at the steps falls into the object's part and the spill's. The pose stage tries the
largest part beside the whole region and keeps whichever pose explains the depth better
(:class:`ctxpose_jax.inference.Predictor` with verification).

Host-side NumPy and OpenCV (a connected-components labelling, not a jitted computation).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["depth_steps", "smooth_parts", "largest_smooth_part"]


def depth_steps(depth: np.ndarray, max_step: float) -> np.ndarray:
    """``(H, W)`` bool: pixels that differ from their left or upper neighbour by more than
    ``max_step`` (metres) in ``depth``, or that have no measurement (depth 0) themselves. Cutting
    these out of a mask leaves one-pixel seams along the steps, which separate the parts."""
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    steps = ~(depth > 0)
    steps[:, 1:] |= np.abs(np.diff(depth, axis=1)) > max_step
    steps[1:] |= np.abs(np.diff(depth, axis=0)) > max_step
    return steps


def _labelled(mask: np.ndarray, depth: np.ndarray, max_step: float):
    """``(labels, sizes, (r0, r1, c0, c1))``: the 4-connected parts of ``mask`` without a step,
    labelled inside its box grown by one pixel where it can be (the steps of its first row and
    column are taken against the pixels before them); None for an empty mask."""
    mask, depth = np.asarray(mask, bool), np.asarray(depth)
    if mask.shape != np.shape(depth):
        raise ValueError(f"mask {mask.shape} and depth {np.shape(depth)} must have one shape")
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return None
    r0, c0 = max(rows[0] - 1, 0), max(cols[0] - 1, 0)
    r1, c1 = rows[-1] + 1, cols[-1] + 1
    window = mask[r0:r1, c0:c1] & ~depth_steps(depth[r0:r1, c0:c1], max_step)
    count, labels = cv2.connectedComponents(window.astype(np.uint8), connectivity=4)
    return labels, np.bincount(labels.ravel(), minlength=count)[1:], (r0, r1, c0, c1)


def _part(shape, labels, label, box) -> np.ndarray:
    r0, r1, c0, c1 = box
    part = np.zeros(shape, bool)
    part[r0:r1, c0:c1] = labels == label
    return part


def smooth_parts(mask: np.ndarray, depth: np.ndarray, max_step: float = 0.02) -> list[np.ndarray]:
    """The parts of ``mask`` ``(H, W)`` that are connected (4-neighbours) without a depth step
    of more than ``max_step`` metres between neighbours, largest first; pixels without depth
    and pixels on a step belong to none."""
    found = _labelled(mask, depth, max_step)
    if found is None:
        return []
    labels, sizes, box = found
    return [_part(np.shape(mask), labels, label, box) for label in 1 + np.argsort(-sizes, kind="stable")]


def largest_smooth_part(mask: np.ndarray, depth: np.ndarray, max_step: float = 0.02) -> np.ndarray:
    """The largest of :func:`smooth_parts` (an empty mask where there is none), without making
    the others."""
    found = _labelled(mask, depth, max_step)
    if found is None or not len(found[1]):
        return np.zeros(np.shape(mask), bool)
    labels, sizes, box = found
    return _part(np.shape(mask), labels, 1 + int(np.argmax(sizes)), box)
