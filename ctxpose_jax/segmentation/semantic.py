"""Segmentation stage: labels, loss, masks and boxes of the objects, mean IoU.

Classes: 0 is the background, ``k + 1`` the object of index ``k`` (its position
in the model's object list). The network (:class:`~ctxpose_jax.models.segmenter.Segmenter`)
sees the colour image downscaled by ``scale`` to a size divisible by 16 (32 with
``stem=2``); its
class probabilities are resized back (bilinear) to the full image. The scenes of LineMOD,
LM-O and YCB-V hold each known object at most once, and the pose pipeline
estimates one pose per object: by default (:func:`one_region_per_object`) each
object's class keeps only its most confident connected region, the rest of its
pixels become background (scattered false positives are what a segmenter
trained on synthetic images gets wrong most on real ones:
``docs/sim_to_real.md``). Per object, as the reference DenseFusion's evaluation:
the mask is every remaining pixel of its class, the bounding box that of its
largest connected component (the crop then keeps only mask pixels inside that
box's crop window).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.data.input_pipeline import largest_region_bbox, normalise_image
from ctxpose_jax.models import layers
from ctxpose_jax.models.segmenter import Segmenter

__all__ = [
    "SegmenterConfig",
    "ObjectRegion",
    "network",
    "init_params",
    "backbone_block",
    "stored_params",
    "loaded_params",
    "network_size",
    "resize_image",
    "prepare_image",
    "resize_labels",
    "segmentation_loss",
    "balanced_class_weights",
    "probabilities",
    "resize_logits",
    "segment",
    "one_region_per_object",
    "final_labels",
    "labeller",
    "ensemble_labeller",
    "ensemble_outputs",
    "masks_from_labels",
    "confusion_matrix",
    "intersection_over_union",
]


class SegmenterConfig(NamedTuple):
    num_objects: int  #: N; the network has N + 1 classes (in a training configuration: 0, set from the data)
    scale: float = 0.4  #: the segmenter sees the image downscaled by this factor
    #: channels of the encoder stages, one stage per entry (the network's capacity; each further stage
    #: doubles the receptive field and the multiple the image's sides must have); backbone "none" only
    widths: tuple = (12, 24, 48, 96)
    #: "group": group normalisation after each 3x3 convolution (:data:`ctxpose_jax.models.segmenter.NORMS`)
    norm: str = "none"
    #: 2: the image's 2 x 2 pixel blocks folded into channels, every stage at half resolution and the
    #: logits upsampled (the full-resolution stages are the step's slowest); 1: the original network
    #: (:data:`ctxpose_jax.models.segmenter.STEMS`)
    stem: int = 1
    #: "none": the encoder-decoder above, trained from scratch; "efficientnet-lite0" (or -lite1, -lite2): an
    #: ImageNet-pretrained backbone (:data:`ctxpose_jax.models.pretrained_segmenter.BACKBONES`, weights from
    #: its PyPI package) under a trained decoder; widths, norm and stem then do not apply
    backbone: str = "none"
    decoder_width: int = 96  #: channels of the pretrained backbone's decoder (a multiple of 16)


def network(config: SegmenterConfig):
    """The network that ``config`` describes: :class:`~ctxpose_jax.models.segmenter.Segmenter`
    or, with a backbone, :class:`~ctxpose_jax.models.pretrained_segmenter.PretrainedSegmenter`."""
    if config.backbone != "none":
        from ctxpose_jax.models.pretrained_segmenter import PretrainedSegmenter

        return PretrainedSegmenter(config.num_objects + 1, config.backbone, config.decoder_width)
    return Segmenter(config.num_objects + 1, tuple(config.widths), config.norm, config.stem)


def _pretrained_backbone(config: SegmenterConfig) -> dict:
    """The package's backbone parameters, as many blocks as the network uses (a new dict of
    the cached, read-only arrays)."""
    return dict(_package_backbone(config.backbone))


@functools.cache
def _package_backbone(backbone: str) -> dict:
    from ctxpose_jax.models import efficientnet
    from ctxpose_jax.models.pretrained_segmenter import BACKBONES, feature_blocks

    variant = BACKBONES[backbone]
    used = max(feature_blocks(variant))
    params = efficientnet.pretrained_params(variant)["params"]
    for layer in params.values():
        for array in layer.values():
            array.setflags(write=False)
    return {k: v for k, v in params.items() if backbone_block(k) <= used}


def init_params(config: SegmenterConfig, rng: jax.Array, size: tuple[int, int]) -> dict:
    """The network's parameters for images of ``size = (h, w)``: random, with a backbone's
    pretrained ones in place (``params["backbone"]``)."""
    params = network(config).init(rng, jnp.zeros((1, *size, 3), jnp.float32))
    if config.backbone == "none":
        return params
    backbone = _pretrained_backbone(config)
    shapes = jax.tree.map(np.shape, params["params"]["backbone"])
    if shapes != jax.tree.map(np.shape, backbone):
        raise ValueError(f"the pretrained {config.backbone} does not fit the network's backbone")
    return {"params": {**params["params"], "backbone": backbone}}


def backbone_block(name: str) -> int:
    """The block index of a backbone layer's name (``stem``: -1)."""
    return -1 if name == "stem" else int(name[5:].split("_")[0])


def stored_params(config: SegmenterConfig, params: dict) -> dict:
    """What a segmenter directory stores of ``params``: without the backbone layers that equal
    the package's pretrained ones (they are read from the package when loaded)."""
    if config.backbone == "none":
        return params
    pretrained = _pretrained_backbone(config)
    changed = {
        name: layer
        for name, layer in params["params"]["backbone"].items()
        if any(not np.array_equal(np.asarray(v), pretrained[name][k]) for k, v in layer.items())
    }
    rest = {k: v for k, v in params["params"].items() if k != "backbone"}
    return {"params": {**rest, **({"backbone": changed} if changed else {})}}


def loaded_params(config: SegmenterConfig, params: dict) -> dict:
    """Stored parameters (:func:`stored_params`) with the backbone's missing layers from the package."""
    if config.backbone == "none":
        return params
    backbone = {**_pretrained_backbone(config), **params["params"].get("backbone", {})}
    return {"params": {**params["params"], "backbone": backbone}}


def network_size(height: int, width: int, scale: float, multiple: int = 16) -> tuple[int, int]:
    """``(h, w)`` the network sees for a ``height x width`` image: scaled, rounded to
    multiples of ``multiple`` (the network's ``size_multiple``)."""
    return tuple(max(multiple, int(round(n * scale / multiple)) * multiple) for n in (height, width))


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


def segmentation_loss(
    logits: jax.Array, labels: jax.Array, object_weight: float = 1.0, class_weights: jax.Array | None = None
) -> jax.Array:
    """Weighted mean per-pixel cross-entropy of ``(..., C)`` logits against ``(...)``
    int labels; object pixels (label > 0) weigh ``object_weight`` times a background
    pixel (objects cover a few percent of a frame: without it the background wins).
    ``class_weights`` ``(C,)``, if given, is each class's pixel weight instead
    (:func:`balanced_class_weights`)."""
    if logits.shape[:-1] != labels.shape:
        raise ValueError(f"logits {logits.shape} do not match labels {labels.shape}")
    log_p = jax.nn.log_softmax(logits, axis=-1)
    # A one-hot product rather than a gather: the gradient is then a product too, where a
    # gather's is a scatter into a zeroed full-size array (XLA's CPU backend runs it slowly).
    one_hot = labels[..., None].astype(jnp.int32) == jnp.arange(logits.shape[-1], dtype=jnp.int32)
    nll = -jnp.sum(jnp.where(one_hot, log_p, 0.0), axis=-1)
    if class_weights is None:
        weight = jnp.where(labels > 0, object_weight, 1.0)
    elif class_weights.shape != logits.shape[-1:]:
        raise ValueError(f"class_weights {class_weights.shape} do not match the logits' {logits.shape[-1]} classes")
    else:
        weight = class_weights[labels]
    return jnp.sum(weight * nll) / jnp.sum(weight)


def balanced_class_weights(pixel_counts: np.ndarray, object_weight: float = 1.0) -> np.ndarray:
    """``(C,)`` float32 class weights from each class's pixel count in the training
    labels (class 0 the background): background 1; the objects share
    ``object_weight`` times their pixels' weight equally, so every object class
    present has the same total weight (a rare object's pixels weigh more), and the
    objects together weigh what ``object_weight`` gives them. Absent objects get
    ``object_weight``."""
    counts = np.asarray(pixel_counts, np.float64)
    if counts.ndim != 1 or counts.size < 2 or np.any(counts < 0):
        raise ValueError(f"pixel_counts must be (C,) non-negative counts with C >= 2, got {counts.shape}")
    objects = counts[1:]
    present = objects > 0
    weights = np.full(counts.shape, object_weight, np.float64)
    weights[0] = 1.0
    if present.any():
        weights[1:][present] = object_weight * objects[present].sum() / (present.sum() * objects[present])
    return weights.astype(np.float32)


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


def confusion_matrix(predicted: np.ndarray, truth: np.ndarray, num_classes: int) -> np.ndarray:
    """``(C, C)`` pixel counts, rows the true class, columns the predicted one."""
    if predicted.shape != truth.shape:
        raise ValueError(f"predicted labels {predicted.shape} and true labels {truth.shape} differ in shape")
    index = truth.astype(np.int64).ravel() * num_classes + predicted.astype(np.int64).ravel()
    return np.bincount(index, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def intersection_over_union(confusion: np.ndarray) -> np.ndarray:
    """Per-class IoU from a confusion matrix (NaN for a class absent from both)."""
    inter = np.diag(confusion).astype(np.float64)
    union = confusion.sum(0) + confusion.sum(1) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, np.nan)
