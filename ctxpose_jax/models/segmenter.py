"""Semantic segmentation of the known objects: image ``(B, H, W, 3)`` -> logits ``(B, H, W, N + 1)``.

The first stage of the paper's pipeline: a vanilla encoder-decoder (no
pretrained backbone) whose classes are the background (class 0) and the ``N``
objects (class ``k + 1`` for object index ``k``). Four encoder stages of two
3x3 convolutions (ReLU) and a 2x2 max pool, then four decoder stages that
upsample by 2 (bilinear) and concatenate the encoder feature of the same scale
(U-Net skips, which keep object boundaries sharp at this small width), then a
1x1 classifier. ``H`` and ``W`` must be multiples of 16.

``norm="group"`` puts a group normalisation (groups of :data:`GROUP_SIZE`
channels, statistics per image, so it behaves the same at batch 1 and in
training) between every 3x3 convolution and its ReLU; ``"none"`` is the plain
network of the first releases.

The network runs on a downscaled image (see
:func:`ctxpose_jax.segmentation.prepare_image`); masks are taken back to full
resolution before the crops are cut.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["Segmenter", "NORMS", "GROUP_SIZE"]

NORMS = ("none", "group")  #: normalisation layers the segmenter can use
GROUP_SIZE = 4  #: channels per group of ``norm="group"``; every width must be a multiple of it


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

    @nn.compact
    def __call__(self, image):
        if image.ndim != 4 or image.shape[-1] != 3 or image.shape[1] % 16 or image.shape[2] % 16:
            raise ValueError(f"image must be (B, H, W, 3) with H and W multiples of 16, got {image.shape}")
        if self.norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {self.norm!r}")
        if self.norm == "group" and any(w % GROUP_SIZE for w in self.widths):
            raise ValueError(f"norm='group' needs widths that are multiples of {GROUP_SIZE}, got {tuple(self.widths)}")
        skips, x = [], image
        for w in self.widths:
            x = _DoubleConv(w, self.norm)(x)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), (2, 2))
        x = _DoubleConv(self.widths[-1], self.norm)(x)
        for w, skip in zip(reversed(self.widths), reversed(skips)):
            b, h, wd, c = skip.shape
            x = jax.image.resize(x, (b, h, wd, x.shape[-1]), "bilinear")
            x = _DoubleConv(w, self.norm)(jnp.concatenate([x, skip], axis=-1))
        return nn.Conv(self.num_classes, (1, 1))(x)
