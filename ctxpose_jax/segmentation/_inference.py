"""From an image to labels, masks and boxes: the network's input, its class probabilities at
the image's size, one region per object, the labeller functions."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.data.input_pipeline import largest_region_bbox, normalise_image
from ctxpose_jax.models import layers
from ctxpose_jax.segmentation._network import SegmenterConfig, network, network_size


def resize_image(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The ``(H, W, 3)`` uint8 RGB image area-resized to ``size = (h, w)`` (itself at that size)."""
    h, w = size
    if rgb.shape[:2] == (h, w):
        return rgb
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)


def prepare_image(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(h, w, 3)`` float32 network input from an ``(H, W, 3)`` uint8 RGB image
    (:func:`resize_image`, ImageNet mean and std)."""
    return normalise_image(resize_image(rgb, size))


def resize_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Labels resized (nearest) to ``size = (h, w)``."""
    h, w = size
    return cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)


class ObjectRegion(NamedTuple):
    obj_index: int
    mask: np.ndarray  #: (H, W) bool, every pixel of the class
    bbox: tuple[int, int, int, int]  #: (x, y, w, h) of the largest connected component
    pixels: int  #: pixels of the class


def resize_logits(logits: jax.Array, out_size: tuple[int, int]) -> jax.Array:
    """``(B, h, w, C)`` logits resized bilinearly to ``out_size`` (as ``jax.image.resize``);
    an upsampling by gathering each output's two neighbours per axis
    (:func:`ctxpose_jax.models.layers.resize_bilinear`, which XLA's CPU backend runs several
    times faster than the resize's dense products; the same values to float32 rounding)."""
    if tuple(out_size) == logits.shape[1:3]:
        return logits
    if out_size[0] >= logits.shape[1] and out_size[1] >= logits.shape[2]:
        return layers.resize_bilinear(logits, *out_size, align_corners=False)
    return jax.image.resize(logits, (logits.shape[0], *out_size, logits.shape[-1]), "bilinear")


def probabilities(params, images: jax.Array, config: SegmenterConfig, out_size: tuple[int, int]) -> jax.Array:
    """``(B, H, W, N + 1)`` float32 class probabilities at ``out_size``: the softmax of the
    segmenter's logits on the network-size ``images``, resized bilinearly to ``out_size``."""
    logits = resize_logits(network(config).apply(params, images), out_size)
    return jax.nn.softmax(logits.astype(jnp.float32), axis=-1)


def segment(
    params, images: jax.Array, config: SegmenterConfig, out_size: tuple[int, int]
) -> tuple[jax.Array, jax.Array]:
    """``(labels, confidence)``, both ``(B, H, W)`` at ``out_size``: the int32 argmax of
    :func:`probabilities` and the float32 probability of that label."""
    p = probabilities(params, images, config, out_size)
    return jnp.argmax(p, axis=-1).astype(jnp.int32), jnp.max(p, axis=-1)


def one_region_per_object(labels: np.ndarray, num_objects: int, confidence: np.ndarray | None = None) -> np.ndarray:
    """``(H, W)`` labels where each object class keeps one connected region (8-connected):
    the one of the largest summed ``confidence`` (its pixel count where
    ``confidence`` is None); the class's other pixels become background (0).

    For scenes with at most one instance of each object (LineMOD, LM-O, YCB-V);
    labels of other values than ``1 .. num_objects`` are kept as they are.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be (H, W), got {labels.shape}")
    if confidence is not None and np.shape(confidence) != labels.shape:
        raise ValueError(f"confidence {np.shape(confidence)} does not match labels {labels.shape}")
    out = labels.copy()
    # One pass finds the object pixels; each class's box (a small part of the frame) comes from them.
    rows, cols = np.nonzero((labels >= 1) & (labels <= num_objects))
    classes = labels[rows, cols]
    for k in np.unique(classes):
        inside = classes == k
        r, c = rows[inside], cols[inside]
        window = np.s_[r.min() : r.max() + 1, c.min() : c.max() + 1]
        mask = labels[window] == k
        count, regions = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
        if count <= 2:
            continue
        weights = None if confidence is None else np.asarray(confidence)[window][mask]
        score = np.bincount(regions[mask], weights=weights, minlength=count)[1:]
        out[window][mask & (regions != 1 + int(np.argmax(score)))] = 0
    return out


def _check_min_confidence(min_confidence: float) -> None:
    if not 0.0 <= min_confidence < 1.0:
        raise ValueError(f"min_confidence must be in [0, 1), got {min_confidence}")


def final_labels(
    labels: np.ndarray, confidence: np.ndarray, num_objects: int, one_region: bool = True, min_confidence: float = 0.0
) -> np.ndarray:
    """The ``(H, W)`` labels :func:`labeller` returns from :func:`segment`'s ``labels``
    and ``confidence`` of one image: pixels less confident than ``min_confidence``
    made background, then (``one_region``) :func:`one_region_per_object`."""
    labels, confidence = np.asarray(labels), np.asarray(confidence)
    if labels.ndim != 2 or confidence.shape != labels.shape:
        raise ValueError(f"labels {labels.shape} and confidence {confidence.shape} must be one (H, W)")
    _check_min_confidence(min_confidence)
    if min_confidence:
        labels = np.where(confidence < min_confidence, 0, labels)
    return one_region_per_object(labels, num_objects, confidence) if one_region else labels


def labeller(
    params, config: SegmenterConfig, one_region: bool = True, min_confidence: float = 0.0, with_confidence: bool = False
):
    """A host-side ``(H, W, 3)`` uint8 RGB -> ``(H, W)`` int32 labels function of a
    trained segmenter: :func:`prepare_image`, then :func:`segment` (as
    :func:`ensemble_outputs` of one member), then :func:`final_labels` (pixels less
    sure than ``min_confidence`` made background; ``one_region``); ``with_confidence``:
    as :func:`ensemble_labeller`."""
    return ensemble_labeller([(params, config)], one_region, min_confidence, with_confidence)


def ensemble_labeller(
    members: Sequence[tuple], one_region: bool = True, min_confidence: float = 0.0, with_confidence: bool = False
):
    """:func:`labeller` of several segmenters of the same classes: :func:`ensemble_outputs`,
    then :func:`final_labels`.

    Args:
      members: ``(params, config)`` of each segmenter (one member: :func:`labeller`).
      with_confidence: return ``(labels, confidence)``, the second the ``(H, W)`` float32
        probability of each pixel's class (what scores a detected object in
        :func:`~ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation`'s mask AP).
    """
    _check_min_confidence(min_confidence)
    outputs = ensemble_outputs(members)
    num_objects = members[0][1].num_objects

    def label(rgb: np.ndarray):
        labels, confidence = outputs(rgb)
        final = final_labels(labels, confidence, num_objects, one_region, min_confidence)
        return (final, confidence) if with_confidence else final

    return label


def ensemble_outputs(members: Sequence[tuple]):
    """A host-side ``(H, W, 3)`` uint8 RGB -> ``(labels, confidence)`` function, both
    ``(H, W)``: the argmax (int32) and the maximum (float32) of the mean of the members'
    :func:`probabilities` (one member: :func:`segment`), each member on
    :func:`prepare_image` at its own ``scale``, all of them compiled together once
    per image size (the last four kept).

    Args:
      members: ``(params, config)`` of each segmenter; their ``num_objects`` agree.
    """
    import functools

    if not members:
        raise ValueError("an ensemble needs at least one (params, config) member")
    classes = {config.num_objects for _, config in members}
    if len(classes) != 1:
        raise ValueError(f"ensemble members label different numbers of objects: {sorted(classes)}")
    params = tuple(p for p, _ in members)
    configs = tuple(c for _, c in members)
    multiples = [network(config).size_multiple for config in configs]

    @functools.lru_cache(maxsize=4)
    def compiled(shape):
        def run(params, images):
            # uint8 in: a quarter of the float input's transfer, the normalisation fused into the network.
            mean = sum(
                probabilities(p, normalise_image(x), c, shape) for p, x, c in zip(params, images, configs, strict=True)
            ) / len(configs)
            return jnp.argmax(mean, axis=-1).astype(jnp.int32), jnp.max(mean, axis=-1)

        return jax.jit(run)

    def outputs(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        images = tuple(
            resize_image(rgb, network_size(*rgb.shape[:2], c.scale, m))[None]
            for c, m in zip(configs, multiples, strict=True)
        )
        labels, confidence = compiled(rgb.shape[:2])(params, images)
        return np.asarray(labels)[0], np.asarray(confidence)[0]

    return outputs


def masks_from_labels(labels: np.ndarray, num_objects: int, min_pixels: int = 1) -> dict[int, ObjectRegion]:
    """Object index -> its region, for every class with at least ``min_pixels`` pixels."""
    counts = np.bincount(labels.ravel(), minlength=num_objects + 1)
    regions = {}
    for k in range(num_objects):
        if counts[k + 1] >= max(min_pixels, 1):
            mask = labels == k + 1
            regions[k] = ObjectRegion(k, mask, largest_region_bbox(mask), int(counts[k + 1]))
    return regions
