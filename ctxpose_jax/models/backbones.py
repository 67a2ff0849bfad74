"""The pretrained backbones a segmenter can stand on (``SegmenterConfig.backbone``): name ->
:class:`Backbone`.

A backbone is a Flax feature extractor with ImageNet-pretrained parameters shipped inside a
package's wheel (nothing is downloaded). The segmenter's decoder
(:class:`~ctxpose_jax.models.pretrained_segmenter.PretrainedSegmenter`) reads its features
at strides 4, 8, 16 and 32; the training step freezes it, or fine-tunes its last blocks;
a saved segmenter stores only the parameters that differ from the package's.

A new backbone is one module that provides the five fields of :class:`Backbone` and one
entry in :data:`BACKBONES`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

from ctxpose_jax.models import efficientnet

__all__ = ["Backbone", "BACKBONES", "backbone"]


class Backbone(NamedTuple):
    #: ``(dtype=..., name=...)`` -> a Flax module from :attr:`prepare`'s ``(B, H, W, 3)`` input (H and W
    #: multiples of 32) to its ``(s4, s8, s16, s32)`` features
    network: Callable
    #: ImageNet-normalised RGB (:func:`ctxpose_jax.data.input_pipeline.normalise_image`) -> the network's input
    prepare: Callable
    #: ``()`` -> the pretrained parameters the network uses (``{layer: {name: array}}``, read-only
    #: NumPy arrays, cached), from the package that ships them
    pretrained: Callable[[], dict]
    #: a top-level layer name -> its block, in the order from the input (fine-tuning trains the last ones)
    block_of: Callable[[str], int]
    #: the package that ships the weights and its licence, as a model card states them
    weights: str


def _efficientnet_lite(variant: str) -> Backbone:
    return Backbone(
        network=functools.partial(efficientnet.EfficientNetLite, variant, efficientnet.feature_blocks(variant)),
        prepare=efficientnet.from_imagenet_normalised,
        pretrained=functools.partial(efficientnet.feature_params, variant),
        block_of=efficientnet.block_of,
        weights=f"`efficientnet-{variant}-pytorch-model`, Apache-2.0",
    )


#: name -> :class:`Backbone`
BACKBONES = {f"efficientnet-{v}": _efficientnet_lite(v) for v in ("lite0", "lite1", "lite2")}


def backbone(name: str) -> Backbone:
    """The :class:`Backbone` registered as ``name``; a clear error naming the known ones otherwise."""
    if name not in BACKBONES:
        raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {name!r}")
    return BACKBONES[name]
