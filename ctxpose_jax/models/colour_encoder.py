"""Colour encoders: image crop ``(B, H, W, 3)`` -> per-pixel embedding ``(B, H, W, 32)``.

* :class:`PSPNetEncoder` - DenseFusion's ``ModifiedResnet``: PSPNet on a dilated
  ResNet-18 without batch norm and without conv biases, a three-stage bilinear
  decoder with PReLU, and a log-softmax over the 32 embedding channels. Layer by
  layer as the reference (``shared/reference/densefusion.md`` section 1), so its
  weights load unchanged.
* :class:`LightEncoder` - the same interface with about 3 % of the FLOPs (0.35 vs
  12.0 GFLOP for a 120x120 crop, as XLA counts them), for fast training on CPUs.

``H`` and ``W`` must be multiples of 8. Dropout (channel-wise, as PyTorch's
``Dropout2d``) needs a ``'dropout'`` rng when ``train`` is True.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.models import layers

EMBEDDING_CHANNELS = 32
# The reference initialises backbone convolutions with He (fan-out) normals.
_he_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _check_image(x):
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] % 8 or x.shape[2] % 8:
        raise ValueError(f"image must be (B, H, W, 3) with H and W multiples of 8, got {x.shape}")


class BasicBlock(nn.Module):
    features: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False

    @nn.compact
    def __call__(self, x):
        d = self.dilation
        conv = lambda s, name: nn.Conv(
            self.features,
            (3, 3),
            (s, s),
            padding=((d, d), (d, d)),
            kernel_dilation=(d, d),
            use_bias=False,
            kernel_init=_he_fan_out,
            name=name,
        )
        y = nn.relu(conv(self.stride, "conv1")(x))
        y = conv(1, "conv2")(y)
        if self.downsample:
            x = nn.Conv(
                self.features,
                (1, 1),
                (self.stride, self.stride),
                use_bias=False,
                kernel_init=_he_fan_out,
                name="downsample",
            )(x)
        return nn.relu(y + x)


class DilatedResNet18(nn.Module):
    """ResNet-18 with output stride 8: layer3 and layer4 keep the resolution and
    dilate their *second* block only (2 and 4), as the reference's ``_make_layer``."""

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(
            64, (7, 7), (2, 2), padding=((3, 3), (3, 3)), use_bias=False, kernel_init=_he_fan_out, name="conv1"
        )(x)
        x = nn.relu(x)
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        plan = [("layer1", 64, 1, 1), ("layer2", 128, 2, 1), ("layer3", 256, 1, 2), ("layer4", 512, 1, 4)]
        channels = 64
        for name, features, stride, dilation in plan:
            x = BasicBlock(features, stride, 1, stride != 1 or channels != features, name=f"{name}_0")(x)
            x = BasicBlock(features, 1, dilation, name=f"{name}_1")(x)
            channels = features
        return x


class PyramidPooling(nn.Module):
    """PSP module: pooled priors at sizes (1, 2, 3, 6), upsampled with
    ``align_corners=False``, concatenated before the features, then a 1x1 conv."""

    sizes: tuple[int, ...] = (1, 2, 3, 6)
    features: int = 1024

    @nn.compact
    def __call__(self, x):
        _, h, w, c = x.shape
        priors = []
        for i, s in enumerate(self.sizes):
            p = nn.Conv(c, (1, 1), use_bias=False, name=f"stage{i}")(layers.adaptive_avg_pool(x, s))
            priors.append(layers.resize_bilinear(p, h, w, align_corners=False))
        y = nn.Conv(self.features, (1, 1), name="bottleneck")(jnp.concatenate(priors + [x], axis=-1))
        return nn.relu(y)


class UpsampleBlock(nn.Module):
    """x2 bilinear (``align_corners=True``) -> 3x3 conv -> PReLU."""

    features: int

    @nn.compact
    def __call__(self, x):
        _, h, w, _ = x.shape
        x = layers.resize_bilinear(x, 2 * h, 2 * w, align_corners=True)
        x = nn.Conv(self.features, (3, 3), padding=((1, 1), (1, 1)), name="conv")(x)
        return layers.PReLU(name="prelu")(x)


class PSPNetEncoder(nn.Module):
    """DenseFusion's colour embedding network (16.9 GFLOP for a 120x120 crop)."""

    @nn.compact
    def __call__(self, image, train: bool = False):
        _check_image(image)
        x = DilatedResNet18(name="backbone")(image)
        x = PyramidPooling(name="psp")(x)
        x = layers.ChannelDropout(0.3)(x, deterministic=not train)
        x = UpsampleBlock(256, name="up1")(x)
        x = layers.ChannelDropout(0.15)(x, deterministic=not train)
        x = UpsampleBlock(64, name="up2")(x)
        x = layers.ChannelDropout(0.15)(x, deterministic=not train)
        x = UpsampleBlock(64, name="up3")(x)
        x = nn.Conv(EMBEDDING_CHANNELS, (1, 1), name="final")(x)
        return jax.nn.log_softmax(x, axis=-1)


class LightEncoder(nn.Module):
    """A small encoder-decoder with PSPNet's interface and output normalisation:
    three strided 3x3 conv stages to 1/8 resolution, a global-context term, and a
    bilinear decoder with skip connections back to full resolution."""

    widths: tuple[int, ...] = (16, 32, 64)

    @nn.compact
    def __call__(self, image, train: bool = False):
        _check_image(image)
        skips, x = [], image
        x = nn.relu(nn.Conv(self.widths[0], (3, 3), padding=1, name="stem")(x))
        for i, f in enumerate(self.widths):
            skips.append(x)
            x = nn.relu(nn.Conv(f, (3, 3), (2, 2), padding=1, name=f"down{i}")(x))
        context = jnp.mean(x, axis=(1, 2), keepdims=True)
        x = nn.relu(
            nn.Conv(self.widths[-1], (1, 1), name="context")(
                jnp.concatenate([x, jnp.broadcast_to(context, x.shape)], axis=-1)
            )
        )
        x = layers.ChannelDropout(0.1)(x, deterministic=not train)
        for i, skip in reversed(list(enumerate(skips))):
            _, h, w, _ = skip.shape
            x = layers.resize_bilinear(x, h, w, align_corners=True)
            x = nn.relu(nn.Conv(skip.shape[-1], (3, 3), padding=1, name=f"up{i}")(jnp.concatenate([x, skip], -1)))
        x = nn.Conv(EMBEDDING_CHANNELS, (1, 1), name="final")(x)
        return jax.nn.log_softmax(x, axis=-1)


ENCODERS = {"pspnet": PSPNetEncoder, "light": LightEncoder}
