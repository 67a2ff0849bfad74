"""Semantic segmentation of the known objects: image ``(B, H, W, 3)`` -> logits ``(B, H, W, N + 1)``.

The first stage of the paper's pipeline: a vanilla encoder-decoder (no
pretrained backbone) whose classes are the background (class 0) and the ``N``
objects (class ``k + 1`` for object index ``k``). One encoder stage per entry of
``widths`` (four by default), each two 3x3 convolutions (ReLU) and a 2x2 max
pool, then as many decoder stages that upsample by 2 (bilinear) and concatenate
the encoder feature of the same scale (U-Net skips, which keep object boundaries
sharp at this small width), then a 1x1 classifier. ``H`` and ``W`` must be
multiples of ``2 ** len(widths) * stem`` (16 with four stages and ``stem=1``); each
further stage doubles the receptive field at a quarter of the previous stage's
pixels.

``stem=2`` folds each 2 x 2 block of pixels into one of 12 channels
(space-to-depth) before the first stage, so every stage runs at half the
resolution (the full-resolution stages, whose few channels make them the
slowest per operation on a CPU, are gone) and the logits are upsampled
bilinearly to the image's size; ``stem=1`` is the network of the first releases.

``norm="group"`` puts a group normalisation (groups of :data:`GROUP_SIZE`
channels, statistics per image, so it behaves the same at batch 1 and in
training) between every 3x3 convolution and its ReLU; ``"none"`` is the plain
network of the first releases.

The network runs on a downscaled image (see
:func:`ctxpose_jax.segmentation.semantic.prepare_image`); masks are taken back to full
resolution before the crops are cut.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["Segmenter", "space_to_depth", "NORMS", "GROUP_SIZE", "STEMS"]

NORMS = ("none", "group")  #: normalisation layers the segmenter can use
GROUP_SIZE = 4  #: channels per group of ``norm="group"``; every width must be a multiple of it
STEMS = (1, 2)  #: space-to-depth factors of the input the segmenter supports


def space_to_depth(x: jax.Array, factor: int) -> jax.Array:
    """``(B, H, W, C)`` -> ``(B, H / f, W / f, f * f * C)``: each ``f x f`` block of
    pixels as one pixel, channel ``(a * f + b) * C + c`` holding ``x[:, f i + a, f j + b, c]``."""
    batch, height, width, channels = x.shape
    if height % factor or width % factor:
        raise ValueError(f"space_to_depth: {x.shape} is not divisible by {factor} in height and width")
    x = x.reshape(batch, height // factor, factor, width // factor, factor, channels).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(batch, height // factor, width // factor, factor * factor * channels)


class _DoubleConv(nn.Module):
    features: int
    norm: str

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            if self.norm == "group":
                x = nn.Conv(self.features, (3, 3), padding="SAME", use_bias=False)(x)
                x = nn.GroupNorm(num_groups=None, group_size=GROUP_SIZE)(x)
            else:
                x = nn.Conv(self.features, (3, 3), padding="SAME")(x)
            x = nn.relu(x)
        return x


class Segmenter(nn.Module):
    num_classes: int  #: objects + 1 (background is class 0)
    widths: Sequence[int] = (12, 24, 48, 96)  #: channels of the encoder stages
    norm: str = "none"  #: normalisation after each 3x3 convolution, one of :data:`NORMS`
    stem: int = 1  #: space-to-depth factor of the input, one of :data:`STEMS` (2: every stage at half resolution)

    @property
    def size_multiple(self) -> int:
        """What the image's height and width must be multiples of: ``2 ** len(widths) * stem``."""
        return 2 ** len(self.widths) * self.stem

    @nn.compact
    def __call__(self, image):
        if self.stem not in STEMS:
            raise ValueError(f"stem must be one of {STEMS}, got {self.stem!r}")
        if not self.widths:
            raise ValueError("widths must name at least one encoder stage, got ()")
        m = self.size_multiple
        if image.ndim != 4 or image.shape[-1] != 3 or image.shape[1] % m or image.shape[2] % m:
            raise ValueError(f"image must be (B, H, W, 3) with H and W multiples of {m}, got {image.shape}")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if self.norm == "group" and any(w % GROUP_SIZE for w in self.widths):
            raise ValueError(f"norm='group' needs widths that are multiples of {GROUP_SIZE}, got {tuple(self.widths)}")
        batch, height, width, _ = image.shape
        x, skips = space_to_depth(image, self.stem), []
        for w in self.widths:
            x = _DoubleConv(w, self.norm)(x)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), (2, 2))
        x = _DoubleConv(self.widths[-1], self.norm)(x)
        for w, skip in zip(reversed(self.widths), reversed(skips), strict=True):
            b, h, wd, c = skip.shape
            x = jax.image.resize(x, (b, h, wd, x.shape[-1]), "bilinear")
            x = _DoubleConv(w, self.norm)(jnp.concatenate([x, skip], axis=-1))
        logits = nn.Conv(self.num_classes, (1, 1))(x)
        if self.stem > 1:
            logits = jax.image.resize(logits, (batch, height, width, self.num_classes), "bilinear")
        return logits
