"""Image augmentations of training images (NumPy and OpenCV, host side).

* :func:`colour_jitter`: mild brightness, contrast, saturation and hue changes (the pose
  crops' and the segmenter frames' default).
* :func:`photometric`: a chain of strong photometric changes of the kind that
  synthetic-only pose methods train with (CosyPose's and GDRNPP's: blur, sharpness,
  contrast, brightness, colour, hue, sensor noise), each step applied with its own
  probability and strength drawn at random.
* :func:`photograph_background`: every pixel that shows no object (label 0) replaced by
  crops of real photographs (:mod:`ctxpose_jax.data.photographs`), the objects' edges
  blended over a pixel or two, so that the rendered objects appear on real clutter.
* :func:`paste_instances`: objects cut from another labelled frame by their labels and
  pasted, scaled and moved, over a frame (Ghiasi et al.'s copy-paste), labels with them, so
  that a few labelled real frames show their objects in new places, sizes and overlaps.

All take and return ``(H, W, 3)`` uint8 RGB and are deterministic given the rng.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colour_jitter", "photometric", "photograph_background", "paste_instances"]


def colour_jitter(image: np.ndarray, rng: np.random.Generator, strength) -> np.ndarray:
    """``image`` ``(H, W, 3)`` uint8 RGB with its brightness, contrast and saturation scaled by
    factors drawn in ``[1 - x, 1 + x]`` and its hue turned by up to ``h`` turns, for ``strength =
    (brightness, contrast, saturation, h)``. Returns uint8 RGB."""
    b, c, s, h = strength
    x = image.astype(np.float32) / 255.0
    x = x * rng.uniform(1 - b, 1 + b)
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - c, 1 + c) + mean
    grey = x.mean(axis=-1, keepdims=True)
    x = (x - grey) * rng.uniform(1 - s, 1 + s) + grey
    hsv = cv2.cvtColor(np.clip(x, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-h, h)) % 360.0
    return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0, 0, 255).astype(np.uint8)


def _blend(x: np.ndarray, other: np.ndarray, factor: float) -> np.ndarray:
    """PIL's ImageEnhance rule: ``other + factor * (x - other)`` (1: ``x`` unchanged)."""
    return other + factor * (x - other)


def photometric(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` ``(H, W, 3)`` uint8 through, in this order and each with the probability in
    brackets: Gaussian blur (0.4; sigma in [0.2, 1.5] px), sharpness (0.3; factor in [0, 4],
    1 unchanged), contrast about the mean grey (0.5; factor log-uniform in [0.4, 2.5]),
    brightness (0.5; a gain in [0.4, 1.6] and a per-channel offset in [-25, 25]), colour
    saturation (0.5; factor in [0, 2.5]), hue (0.3; a shift in [-0.05, 0.05] turns) and
    Gaussian sensor noise (0.3; sigma in [2, 10] grey levels). Returns uint8 RGB."""
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"photometric takes (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    x = rgb.astype(np.float32)
    if rng.uniform() < 0.4:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.2, 1.5)))
    if rng.uniform() < 0.3:
        smooth = cv2.GaussianBlur(x, (0, 0), 1.0)
        x = _blend(x, smooth, float(rng.uniform(0.0, 4.0)))
    if rng.uniform() < 0.5:
        x = _blend(x, x.mean(), float(np.exp(rng.uniform(np.log(0.4), np.log(2.5)))))
    if rng.uniform() < 0.5:
        x = x * float(rng.uniform(0.4, 1.6)) + rng.uniform(-25, 25, 3).astype(np.float32)
    if rng.uniform() < 0.5:
        x = _blend(x, x.mean(axis=-1, keepdims=True), float(rng.uniform(0.0, 2.5)))
    if rng.uniform() < 0.3:
        hsv = cv2.cvtColor(np.clip(x / 255.0, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * float(rng.uniform(-0.05, 0.05))) % 360.0
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    if rng.uniform() < 0.3:
        x = x + rng.normal(0.0, float(rng.uniform(2.0, 10.0)), x.shape).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def photograph_background(rgb: np.ndarray, labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``rgb`` ``(H, W, 3)`` uint8 with the pixels whose ``labels`` ``(H, W)`` are 0 replaced
    by real photographs: a mosaic of 1 to 3 by 1 to 3 cells, each a random crop of a random
    photograph (:func:`~ctxpose_jax.data.photographs.photograph`), so that the background
    has the detail and the edges of real clutter rather than one blurred enlargement. The
    object mask's edge is feathered with a Gaussian of sigma in [0, 1.5] px so that no hard
    cut-out border is left to key on. Needs the ``photos`` extra. Returns uint8 RGB."""
    from ctxpose_jax.data import photographs

    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.shape[:2] != labels.shape:
        raise ValueError(
            f"photograph_background takes (H, W, 3) rgb and (H, W) labels, got {rgb.shape} and {labels.shape}"
        )
    h, w = labels.shape
    rows = np.linspace(0, h, int(rng.integers(1, 4)) + 1).astype(int)
    cols = np.linspace(0, w, int(rng.integers(1, 4)) + 1).astype(int)
    background = np.empty((h, w, 3), np.float32)
    for r0, r1 in zip(rows[:-1], rows[1:], strict=True):
        for c0, c1 in zip(cols[:-1], cols[1:], strict=True):
            cell = photographs.photograph(rng, max(r1 - r0, c1 - c0))
            background[r0:r1, c0:c1] = cell[: r1 - r0, : c1 - c0] * 255.0
    alpha = (labels > 0).astype(np.float32)
    sigma = float(rng.uniform(0.0, 1.5))
    if sigma > 0.3:
        alpha = cv2.GaussianBlur(alpha, (0, 0), sigma)
    out = alpha[..., None] * rgb.astype(np.float32) + (1.0 - alpha[..., None]) * background
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def paste_instances(rgb, labels, source_rgb, source_labels, rng: np.random.Generator, count: int = 3,
                    scale: float = 0.3):  # fmt: skip
    """``(rgb, labels)`` with up to ``count`` of the objects of ``source_labels`` (their classes
    drawn without replacement among the source's non-zero labels) pasted over them: each
    object's pixels (all of its class in the source) scaled by a log-uniform factor in
    ``[1 / (1 + scale), 1 + scale]`` (bilinear colour, nearest mask) and placed at a random
    position where its box fits the frame (an object larger than the frame is cut to it), in
    front of what was there; the labels there become the object's class. The images are
    ``(H, W, 3)`` uint8 and the labels ``(H, W)`` ints, the source's of any size."""
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.shape[:2] != labels.shape:
        raise ValueError(f"paste_instances takes (H, W, 3) rgb and (H, W) labels, got {rgb.shape} and {labels.shape}")
    if source_rgb.ndim != 3 or source_rgb.shape[-1] != 3 or source_rgb.shape[:2] != source_labels.shape:
        raise ValueError(
            f"paste_instances takes (H, W, 3) source_rgb and (H, W) source_labels, got {source_rgb.shape} and "
            f"{source_labels.shape}"
        )
    if count < 0 or scale < 0:
        raise ValueError(f"count and scale must be >= 0, got {count} and {scale}")
    rgb, labels = rgb.copy(), labels.copy()
    classes = np.unique(source_labels[source_labels > 0])
    if count == 0 or classes.size == 0:
        return rgb, labels
    h, w = labels.shape
    for c in rng.choice(classes, min(count, classes.size), replace=False):
        rows, cols = np.nonzero(source_labels == c)
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        patch, mask = source_rgb[r0:r1, c0:c1], (source_labels[r0:r1, c0:c1] == c).astype(np.uint8)
        factor = float(np.exp(rng.uniform(-np.log1p(scale), np.log1p(scale))))
        ph, pw = max(1, round(patch.shape[0] * factor)), max(1, round(patch.shape[1] * factor))
        patch = cv2.resize(patch, (pw, ph), interpolation=cv2.INTER_LINEAR)
        mask = cv2.resize(mask, (pw, ph), interpolation=cv2.INTER_NEAREST).astype(bool)
        patch, mask = patch[:h, :w], mask[:h, :w]
        y, x = int(rng.integers(0, h - patch.shape[0] + 1)), int(rng.integers(0, w - patch.shape[1] + 1))
        window = np.s_[y : y + patch.shape[0], x : x + patch.shape[1]]
        rgb[window][mask] = patch[mask]
        labels[window][mask] = c
    return rgb, labels
