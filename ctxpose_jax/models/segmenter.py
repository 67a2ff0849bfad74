"""Semantic segmentation of the known objects: image ``(B, H, W, 3)`` -> logits ``(B, H, W, N + 1)``.

The first stage of the paper's pipeline: a vanilla encoder-decoder (no
pretrained backbone) whose classes are the background (class 0) and the ``N``
objects (class ``k + 1`` for object index ``k``). Four encoder stages of two
3x3 convolutions (ReLU) and a 2x2 max pool, then four decoder stages that
upsample by 2 (bilinear) and concatenate the encoder feature of the same scale
(U-Net skips, which keep object boundaries sharp at this small width), then a
1x1 classifier. ``H`` and ``W`` must be multiples of 16.

The network runs on a downscaled image (see
:func:`ctxpose_jax.segmentation.prepare_image`); masks are taken back to full
resolution before the crops are cut.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["Segmenter"]


class _DoubleConv(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Conv(self.features, (3, 3), padding="SAME")(x))
        return nn.relu(nn.Conv(self.features, (3, 3), padding="SAME")(x))


class Segmenter(nn.Module):
    num_classes: int  #: objects + 1 (background is class 0)
    widths: Sequence[int] = (12, 24, 48, 96)  #: channels of the encoder stages

    @nn.compact
    def __call__(self, image):
        if image.ndim != 4 or image.shape[-1] != 3 or image.shape[1] % 16 or image.shape[2] % 16:
            raise ValueError(f"image must be (B, H, W, 3) with H and W multiples of 16, got {image.shape}")
        skips, x = [], image
        for w in self.widths:
            x = _DoubleConv(w)(x)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), (2, 2))
        x = _DoubleConv(self.widths[-1])(x)
        for w, skip in zip(reversed(self.widths), reversed(skips)):
            b, h, wd, c = skip.shape
            x = jax.image.resize(x, (b, h, wd, x.shape[-1]), "bilinear")
            x = _DoubleConv(w)(jnp.concatenate([x, skip], axis=-1))
        return nn.Conv(self.num_classes, (1, 1))(x)
