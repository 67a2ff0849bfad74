"""The segmenter's network and its parameters: what ``SegmenterConfig`` describes, the
parameters it starts from (random, a pretrained backbone's in place) and what a segmenter
directory stores of them."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.models import backbones
from ctxpose_jax.models.segmenter import Segmenter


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
    #: ImageNet-pretrained backbone (:data:`ctxpose_jax.models.backbones.BACKBONES`, weights from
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
    """The package's backbone parameters, the layers the network uses (a new dict of the
    cached, read-only arrays)."""
    return dict(backbones.backbone(config.backbone).pretrained())


def init_params(config: SegmenterConfig, rng: jax.Array, size: tuple[int, int]) -> dict:
    """The network's parameters for images of ``size = (h, w)``: random, with a backbone's
    pretrained ones in place (``params["backbone"]``)."""
    # Compiled: Flax's eager init runs the forward pass op by op (3x slower for EfficientNet).
    params = jax.jit(network(config).init)(rng, jnp.zeros((1, *size, 3), jnp.float32))
    if config.backbone == "none":
        return params
    backbone = _pretrained_backbone(config)
    shapes = jax.tree.map(np.shape, params["params"]["backbone"])
    if shapes != jax.tree.map(np.shape, backbone):
        raise ValueError(f"the pretrained {config.backbone} does not fit the network's backbone")
    return {"params": {**params["params"], "backbone": backbone}}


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
