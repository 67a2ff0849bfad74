"""From RGB-D frames on disk to fixed-shape batches for the jitted networks.

Per object instance, as the reference DenseFusion prepares it
(DenseFusion's ``datasets/linemod/dataset.py``):

1. the bounding box is grown to DenseFusion's crop: height and width each
   rounded up to the next value of the border list ``[40, 80, ..., 680]``,
   centred on the box and shifted back inside the image;
2. the chosen pixels are the crop's pixels inside the mask with valid depth;
   ``num_points`` of them are kept (a random subset in image order when there are
   more, cyclic repetition when fewer);
3. their depth is back-projected to the camera frame (metres, integer pixel
   centres, :func:`ctxpose_jax.lib3d.geometry.backproject`);
4. the colour crop is normalised, and ``num_model_points`` random model vertices
   and the target (those points under the ground-truth pose) are drawn.

**Fixed shapes.** Border-list crops come in many sizes, and every new shape
recompiles the jitted step. We resize every colour crop to one square size
(``crop_size``) and map each chosen pixel to its place in the resized crop; the
cloud keeps the full-resolution geometry. One compilation serves every object
size, and the colour encoder sees objects at a similar scale whatever their
distance.

An instance with an empty mask, or fewer than ``min_points`` valid points, is
not an error: it becomes a :class:`Lost` sample with the reason, which training
skips and counts and evaluation scores as a failure.

Image normalisation: by default ``(rgb / 255 - mean) / std`` (ImageNet mean and
std); ``reference_normalisation=True`` applies the mean and std to 0..255 values
as the reference's code does, for DenseFusion-compatible weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

from ctxpose_jax.data import augment
from ctxpose_jax.lib3d.depth_fit import DepthWindow, depth_window

__all__ = [
    "label_image",
    "BORDER_LIST",
    "PipelineConfig",
    "Frame",
    "Instance",
    "Sample",
    "Lost",
    "Batch",
    "bbox_of",
    "largest_region_bbox",
    "crop_window",
    "prepare_sample",
    "stack_samples",
    "check_frame",
    "normalise_image",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]

BORDER_LIST = [-1] + list(range(40, 681, 40))
#: ImageNet channel statistics (RGB, on 0..1 values) every network input is normalised with
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class PipelineConfig(NamedTuple):
    num_points: int = 500  #: observed points per sample (the reference's num_points)
    num_model_points: int = 500  #: model points per sample (num_pt_mesh_small)
    crop_size: int = 80  #: side of the square colour crop fed to the encoder (multiple of 8)
    min_points: int = 50  #: fewer valid points than this: the sample is lost
    reference_normalisation: bool = False  #: mean/std on 0..255 values, as the reference
    augment: bool = False  #: training augmentation (colour jitter, noise, occlusion)
    translation_noise: float = 0.03  #: metres, uniform per axis, added to cloud and target
    colour_jitter: tuple = (0.2, 0.2, 0.2, 0.05)  #: brightness, contrast, saturation, hue
    occlusion_probability: float = 0.3  #: chance of cutting a random box out of the mask
    #: cells of the side of each sample's depth window (the crop window's depth and mask, for the fit
    #: score that verifies poses: :mod:`ctxpose_jax.lib3d.depth_fit`); 0: none
    fit_window: int = 0


class Frame(NamedTuple):
    """One RGB-D image with its camera (what a reader returns)."""

    rgb: np.ndarray  #: (H, W, 3) uint8
    depth: np.ndarray  #: (H, W) float32 metres, 0 = no measurement
    K: np.ndarray  #: (3, 3)
    source: str  #: where it came from, for messages


class Instance(NamedTuple):
    """One annotated object in a frame."""

    obj_id: int
    mask: np.ndarray  #: (H, W) bool visible mask
    bbox: tuple[int, int, int, int]  #: (x, y, w, h) pixels
    R: np.ndarray  #: (3, 3) model to camera
    t: np.ndarray  #: (3,) metres


class Sample(NamedTuple):
    image: np.ndarray  #: (S, S, 3) float32 normalised crop
    points: np.ndarray  #: (N, 3) float32 cloud, camera frame, metres
    choose: np.ndarray  #: (N,) int32 flat indices into the S x S crop
    model_points: np.ndarray  #: (M, 3) float32, model frame
    target: np.ndarray  #: (M, 3) float32, model points under the (noisy) GT pose
    R_gt: np.ndarray  #: (3, 3) float32
    t_gt: np.ndarray  #: (3,) float32 (with the same translation noise as the target)
    obj: int  #: object index (position in the dataset's object list)
    symmetric: bool
    #: the crop window's depth and mask (``fit_window`` cells a side; None without ``fit_window``)
    depth_window: DepthWindow | None = None


class Lost(NamedTuple):
    """An instance that cannot be used, and why."""

    obj: int
    kind: str  #: "empty mask" or "too few points"
    detail: str = ""
    key: tuple = ()  #: the instance in its dataset (:meth:`PoseDataset.key`), when known


class Batch(NamedTuple):
    """``B`` samples stacked; ``valid[b]`` is False for lost samples (zeros elsewhere)."""

    image: np.ndarray  #: (B, S, S, 3)
    points: np.ndarray  #: (B, N, 3)
    choose: np.ndarray  #: (B, N)
    model_points: np.ndarray  #: (B, M, 3)
    target: np.ndarray  #: (B, M, 3)
    R_gt: np.ndarray  #: (B, 3, 3)
    t_gt: np.ndarray  #: (B, 3)
    obj: np.ndarray  #: (B,) int32
    symmetric: np.ndarray  #: (B,) bool
    valid: np.ndarray  #: (B,) bool
    depth_window: DepthWindow | None = None  #: (B, D, D) depths and masks, (B, 4) windows, (B, 3, 3) cameras


def check_frame(frame: Frame) -> None:
    """Raises ``ValueError`` naming the problem for frames no instance can use."""
    where = frame.source
    if frame.rgb.ndim != 3 or frame.rgb.shape[2] != 3 or frame.rgb.dtype != np.uint8:
        raise ValueError(f"{where}: colour image must be (H, W, 3) uint8, got {frame.rgb.shape} {frame.rgb.dtype}")
    if frame.depth.shape != frame.rgb.shape[:2]:
        raise ValueError(
            f"{where}: depth image {frame.depth.shape} and colour image {frame.rgb.shape[:2]} differ in size"
        )
    K = np.asarray(frame.K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"{where}: camera matrix K must be a finite (3, 3) with positive focal lengths, got {K.tolist()}"
        )
    if not np.any(frame.depth > 0):
        raise ValueError(f"{where}: depth image has no valid (non-zero) measurement")


def bbox_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of every pixel of a mask (``w`` and ``h`` count pixels); zeros when empty."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return (0, 0, 0, 0)
    return (int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))


def largest_region_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` of the largest connected region of a mask (the reference's
    ``mask_to_bbox`` on its largest contour); zeros for an empty mask."""
    mask = np.asarray(mask)
    x0, y0, width, height = bbox_of(mask)
    if width == 0:
        return (0, 0, 0, 0)
    # Labelled inside the mask's box (a small part of the frame): the same regions, in the same order.
    window = mask[y0 : y0 + height, x0 : x0 + width]
    count, labels, stats, _ = cv2.connectedComponentsWithStats(window.astype(np.uint8), connectivity=8)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = (int(v) for v in stats[best, :4])
    return (x + x0, y + y0, w, h)


def crop_window(bbox, height: int = 480, width: int = 640) -> tuple[int, int, int, int]:
    """DenseFusion's ``get_bbox``: ``(rmin, rmax, cmin, cmax)`` of the crop for an
    ``(x, y, w, h)`` box, each side rounded up to the border list and kept inside
    the image (generalised from 480 x 640 to any size)."""
    x, y, w, h = (int(v) for v in bbox)
    rmin, rmax, cmin, cmax = max(y, 0), min(y + h, height - 1), max(x, 0), min(x + w, width - 1)

    def rounded(size):
        for lo, hi in zip(BORDER_LIST[:-1], BORDER_LIST[1:], strict=True):
            if lo < size < hi:
                return hi
        return size

    r_b, c_b = rounded(rmax - rmin), rounded(cmax - cmin)
    centre_r, centre_c = int((rmin + rmax) / 2), int((cmin + cmax) / 2)
    rmin, rmax = centre_r - int(r_b / 2), centre_r + int(r_b / 2)
    cmin, cmax = centre_c - int(c_b / 2), centre_c + int(c_b / 2)
    if rmin < 0:
        rmax, rmin = rmax - rmin, 0
    if cmin < 0:
        cmax, cmin = cmax - cmin, 0
    if rmax > height:
        rmin, rmax = rmin - (rmax - height), height
    if cmax > width:
        cmin, cmax = cmin - (cmax - width), width
    return max(rmin, 0), rmax, max(cmin, 0), cmax


def normalise_image(image: np.ndarray, reference: bool = False) -> np.ndarray:
    """float32 network input from a uint8 RGB image: ImageNet mean and std on 0..1
    values, or with ``reference`` on 0..255 values, as the reference DenseFusion
    (for weights imported from it)."""
    x = image.astype(np.float32)
    if reference:
        return (x - IMAGENET_MEAN) / IMAGENET_STD
    return (x / 255.0 - IMAGENET_MEAN) / IMAGENET_STD


def _cut_occluder(crop: np.ndarray, mask: np.ndarray, rng: np.random.Generator):
    """Pastes a random-coloured box over part of the object: its pixels leave the
    mask (as a real occluder's would) and show clutter instead."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return crop, mask
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    h = int(rng.uniform(0.2, 0.5) * (r1 - r0)) + 1
    w = int(rng.uniform(0.2, 0.5) * (c1 - c0)) + 1
    top = int(rng.integers(r0 - h // 2, max(r1 - h // 2, r0 - h // 2 + 1)))
    left = int(rng.integers(c0 - w // 2, max(c1 - w // 2, c0 - w // 2 + 1)))
    top, left = max(top, 0), max(left, 0)
    crop, mask = crop.copy(), mask.copy()
    crop[top : top + h, left : left + w] = rng.integers(0, 256, 3) * rng.uniform(0.6, 1.0, (1, 1, 1))
    mask[top : top + h, left : left + w] = False
    return crop, mask


def prepare_sample(
    frame: Frame,
    instance: Instance,
    model_vertices: np.ndarray,
    obj_index: int,
    symmetric: bool,
    config: PipelineConfig,
    rng: np.random.Generator,
) -> Sample | Lost:
    """One network sample from an annotated instance (see the module docstring).

    Args:
      frame: the RGB-D frame (checked with :func:`check_frame` by the caller).
      instance: the object's mask, box and ground-truth pose.
      model_vertices: ``(V, 3)`` model points in metres (None at inference: the
        model points and target are zeros).
      obj_index, symmetric: the object's index and type.
      config: the pipeline settings; rng: randomness of this sample.
    """
    height, width = frame.depth.shape
    x, y, w, h = instance.bbox
    if w <= 0 or h <= 0 or not instance.mask.any():
        return Lost(obj_index, "empty mask")
    rmin, rmax, cmin, cmax = crop_window(instance.bbox, height, width)
    crop = frame.rgb[rmin:rmax, cmin:cmax]
    mask = instance.mask[rmin:rmax, cmin:cmax]
    if config.augment and rng.random() < config.occlusion_probability:
        crop, mask = _cut_occluder(crop, mask, rng)
    depth = frame.depth[rmin:rmax, cmin:cmax]
    chosen = np.flatnonzero(mask & (depth > 0))
    if len(chosen) < config.min_points:
        return Lost(obj_index, "too few points", f"{len(chosen)} valid points, fewer than {config.min_points}")
    n = config.num_points
    if len(chosen) > n:
        chosen = np.sort(rng.choice(chosen, n, replace=False))
    else:
        chosen = np.resize(chosen, n)  # cyclic repetition, as np.pad(..., 'wrap')
    hc, wc = depth.shape
    r, c = chosen // wc, chosen % wc
    z = depth.ravel()[chosen].astype(np.float64)
    K = frame.K
    points = np.stack([(c + cmin - K[0, 2]) * z / K[0, 0], (r + rmin - K[1, 2]) * z / K[1, 1], z], -1)
    s = config.crop_size
    choose = np.minimum((r + 0.5) * s / hc, s - 1).astype(np.int32) * s + np.minimum((c + 0.5) * s / wc, s - 1).astype(
        np.int32
    )
    if config.augment:
        crop = augment.colour_jitter(crop, rng, config.colour_jitter)
    image = normalise_image(
        cv2.resize(np.ascontiguousarray(crop), (s, s), interpolation=cv2.INTER_LINEAR), config.reference_normalisation
    )
    if model_vertices is None:  # inference: no targets
        model_points = np.zeros((config.num_model_points, 3))
    else:
        pick = rng.choice(
            len(model_vertices), config.num_model_points, replace=len(model_vertices) < config.num_model_points
        )
        model_points = model_vertices[pick]
    t = np.asarray(instance.t, np.float64)
    if config.augment and config.translation_noise > 0:
        noise = rng.uniform(-config.translation_noise, config.translation_noise, 3)
        points, t = points + noise, t + noise
    target = model_points @ np.asarray(instance.R).T + t
    f32 = lambda a: np.asarray(a, np.float32)
    window = None
    if config.fit_window:
        window = depth_window(frame.depth, instance.mask, K, (rmin, rmax, cmin, cmax), config.fit_window)
    return Sample(
        image,
        f32(points),
        choose,
        f32(model_points),
        f32(target),
        f32(instance.R),
        f32(t),
        int(obj_index),
        bool(symmetric),
        window,
    )


def stack_samples(samples: Sequence[Sample | Lost], config: PipelineConfig) -> Batch:
    """Stacks samples into a :class:`Batch`; lost ones become zero rows with
    ``valid`` False (and their object index kept)."""
    s, n, m = config.crop_size, config.num_points, config.num_model_points
    empty = Sample(
        np.zeros((s, s, 3), np.float32),
        np.zeros((n, 3), np.float32),
        np.zeros(n, np.int32),
        np.zeros((m, 3), np.float32),
        np.zeros((m, 3), np.float32),
        np.eye(3, dtype=np.float32),
        np.zeros(3, np.float32),
        0,
        False,
    )
    if config.fit_window:
        d = config.fit_window
        zeros = np.zeros((d, d), np.float32)
        blank = DepthWindow(zeros, zeros, zeros, zeros, np.array([0, 0, 1, 1], np.float32), np.eye(3, dtype=np.float32))
        empty = empty._replace(depth_window=blank)
    rows = [x if isinstance(x, Sample) else empty._replace(obj=x.obj) for x in samples]
    stacked = [np.stack([getattr(r, f) for r in rows]) for f in Sample._fields[:-1]]
    windows = None
    if config.fit_window:
        windows = DepthWindow(*(np.stack([getattr(r.depth_window, f) for r in rows]) for f in DepthWindow._fields))
    valid = np.array([isinstance(x, Sample) for x in samples])
    batch = Batch(*stacked, valid=valid, depth_window=windows)
    return batch._replace(obj=batch.obj.astype(np.int32), symmetric=batch.symmetric.astype(bool))


def label_image(shape: tuple[int, int], masks: Sequence[tuple[int, np.ndarray]]) -> np.ndarray:
    """``(H, W)`` int32 labels from ``(object index, visible mask)`` pairs."""
    labels = np.zeros(shape, np.int32)
    for index, mask in masks:
        labels[mask] = index + 1
    return labels
