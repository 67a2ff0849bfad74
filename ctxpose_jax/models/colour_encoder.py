"""Colour encoders: image crop ``(B, H, W, 3)`` -> per-pixel embedding ``(B, H, W, 32)``,
or ``(B, N, 32)`` at ``N`` chosen pixels.

* :class:`PSPNetEncoder` - DenseFusion's ``ModifiedResnet``: PSPNet on a dilated
  ResNet-18 without batch norm and without conv biases, a three-stage bilinear
  decoder with PReLU, and a log-softmax over the 32 embedding channels. Layer by
  layer as the reference (DenseFusion's ``lib/pspnet.py``), so its
  weights load unchanged.
  Its decoder runs each convolution's channel products before the bilinear
  upsampling that precedes it (they commute): the same values to float32 rounding,
  with 6.4 instead of 11.8 GFLOP for a 120x120 crop, as XLA counts them.
* :class:`LightEncoder` - the same interface with about 5 % of the FLOPs (0.30
  GFLOP), for fast training on CPUs.

``H`` and ``W`` must be multiples of 8. ``compute_dtype`` ``"bfloat16"`` runs the PSPNet's
convolutions of 128 or more input channels as bfloat16 products with float32
accumulation (:func:`~ctxpose_jax.models.precision.conv`); parameters and the
embedding stay float32. Dropout (channel-wise, as PyTorch's
``Dropout2d``) needs a ``'dropout'`` rng when ``train`` is True.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.models import layers, precision

EMBEDDING_CHANNELS = 32
# The reference initialises backbone convolutions with He (fan-out) normals.
_he_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _check_image(x):
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] % 8 or x.shape[2] % 8:
        raise ValueError(f"image must be (B, H, W, 3) with H and W multiples of 8, got {x.shape}")


def embedding_at_pixels(embedding, pixels):
    """``embedding`` ``(B, H, W, C)`` at the flat row-major pixel indices
    ``pixels`` ``(B, N)`` -> ``(B, N, C)``."""
    b, h, w, c = embedding.shape
    if pixels.ndim != 2 or pixels.shape[0] != b:
        raise ValueError(f"pixels must be (B, N) with B = {b}, got {pixels.shape}")
    return jnp.take_along_axis(embedding.reshape(b, h * w, c), pixels[..., None].astype(jnp.int32), axis=1)


def _check_pixels(image, pixels):
    if pixels is not None and (pixels.ndim != 2 or pixels.shape[0] != image.shape[0]):
        raise ValueError(f"pixels must be (B, N) with B = {image.shape[0]}, got {pixels.shape}")


class BasicBlock(nn.Module):
    features: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        d = self.dilation
        conv = lambda s, name: precision.conv(
            self.features,
            (3, 3),
            self.compute_dtype,
            strides=(s, s),
            padding=((d, d), (d, d)),
            kernel_dilation=(d, d),
            use_bias=False,
            kernel_init=_he_fan_out,
            name=name,
        )
        y = nn.relu(conv(self.stride, "conv1")(x))
        y = conv(1, "conv2")(y)
        if self.downsample:
            x = precision.conv(
                self.features,
                (1, 1),
                self.compute_dtype,
                strides=(self.stride, self.stride),
                use_bias=False,
                kernel_init=_he_fan_out,
                name="downsample",
            )(x)
        return nn.relu(y + x)


class DilatedResNet18(nn.Module):
    """ResNet-18 with output stride 8: layer3 and layer4 keep the resolution and
    dilate their *second* block only (2 and 4), as the reference's ``_make_layer``."""

    compute_dtype: str = "float32"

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
            downsample = stride != 1 or channels != features
            x = BasicBlock(features, stride, 1, downsample, self.compute_dtype, name=f"{name}_0")(x)
            x = BasicBlock(features, 1, dilation, compute_dtype=self.compute_dtype, name=f"{name}_1")(x)
            channels = features
        return x


class PyramidPooling(nn.Module):
    """PSP module: pooled priors at sizes (1, 2, 3, 6), upsampled with
    ``align_corners=False``, concatenated before the features, then a 1x1 conv and
    ReLU.

    The 1x1 conv of the concatenation runs as the sum of its blocks' products, each
    prior's at its pooled size before the upsampling (which commutes with it): the
    same values to float32 rounding; the module costs 0.32 instead of 1.21 GFLOP
    for a 120 x 120 crop, as XLA counts them. Parameters as ``nn.Conv``'s ``bottleneck`` (rows in the order
    priors, features).
    """

    sizes: tuple[int, ...] = (1, 2, 3, 6)
    features: int = 1024
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        _, h, w, c = x.shape
        kernel, bias = precision.ConvWeights(self.features, (1, 1), name="bottleneck")(c * (len(self.sizes) + 1))
        blocks = kernel.reshape(len(self.sizes) + 1, c, self.features)
        y = precision.channel_product(x, blocks[-1], self.compute_dtype) + bias
        for i, s in enumerate(self.sizes):
            p = precision.conv(c, (1, 1), self.compute_dtype, use_bias=False, name=f"stage{i}")(
                layers.adaptive_avg_pool(x, s)
            )
            p = precision.channel_product(p, blocks[i], self.compute_dtype)
            y = y + layers.resize_bilinear(p, h, w, align_corners=False)
        return nn.relu(y)


class UpsampleBlock(nn.Module):
    """x2 bilinear (``align_corners=True``) -> 3x3 conv -> PReLU, computed as the
    resize of the conv's tap products (:func:`~ctxpose_jax.models.layers.conv_of_resize`,
    the same values with a quarter of the products' FLOPs). Parameters as
    ``nn.Conv``'s ``conv``.

    With ``pixels`` ``(B, N)`` (flat indices into the upsampled map), the block is
    evaluated at those pixels only and returns ``(B, N, features)``: the same
    values, from each pixel's 3 x 3 neighbourhood of the upsampled map
    (:func:`~ctxpose_jax.models.layers.bilinear_neighbourhoods`), with the same
    parameters.
    """

    features: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x, pixels=None):
        b, h, w, c = x.shape
        kernel, bias = precision.ConvWeights(self.features, (3, 3), name="conv")(c)
        if pixels is None:
            x = layers.conv_of_resize(x, kernel, bias, 2 * h, 2 * w, True, self.compute_dtype)
        else:
            n = pixels.shape[1]
            x = layers.bilinear_neighbourhoods(x, pixels, 2 * h, 2 * w, align_corners=True)
            x = precision.channel_product(
                x.reshape(b, n, 9 * c), kernel.reshape(9 * c, self.features), self.compute_dtype, c
            )
            x = x + bias
        return layers.PReLU(name="prelu")(x)


class PSPNetEncoder(nn.Module):
    """DenseFusion's colour embedding network (6.4 GFLOP for a 120x120 crop, 11.8
    in the reference's order of operations).

    With ``pixels`` ``(B, N)`` (flat row-major indices into the crop), returns the
    embedding at those pixels, ``(B, N, 32)``, and evaluates the last decoder stage
    (the full-resolution 3 x 3 convolution) and the output layer there only (6.0
    GFLOP at 500 pixels, 10.7 in the reference's order).
    """

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, image, train: bool = False, pixels=None):
        _check_image(image)
        _check_pixels(image, pixels)
        dtype = self.compute_dtype
        x = DilatedResNet18(dtype, name="backbone")(image)
        x = PyramidPooling(compute_dtype=dtype, name="psp")(x)
        x = layers.ChannelDropout(0.3)(x, deterministic=not train)
        x = UpsampleBlock(256, dtype, name="up1")(x)
        x = layers.ChannelDropout(0.15)(x, deterministic=not train)
        x = UpsampleBlock(64, dtype, name="up2")(x)
        x = layers.ChannelDropout(0.15)(x, deterministic=not train)
        x = UpsampleBlock(64, dtype, name="up3")(x, pixels)
        if pixels is not None:
            x = x[:, :, None]  # (B, N, 1, 64): the points as an N x 1 image for the 1 x 1 conv
        x = precision.conv(EMBEDDING_CHANNELS, (1, 1), dtype, name="final")(x)
        if pixels is not None:
            x = x[:, :, 0]
        return jax.nn.log_softmax(x, axis=-1)


class LightEncoder(nn.Module):
    """A small encoder-decoder with PSPNet's interface and output normalisation:
    three strided 3x3 conv stages to 1/8 resolution, a global-context term, and a
    bilinear decoder with skip connections back to full resolution."""

    widths: tuple[int, ...] = (16, 32, 64)
    #: accepted for the common interface; the convolutions stay float32 (with its widest,
    #: 128 input channels, as bfloat16 products the encoder took 3.4 against 3.0 ms per crop)
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, image, train: bool = False, pixels=None):
        """See :class:`PSPNetEncoder` (with ``pixels``, the full-resolution stage and the
        output layer run at those pixels only)."""
        _check_image(image)
        _check_pixels(image, pixels)
        conv = lambda features, kernel, name, **kw: nn.Conv(features, kernel, name=name, **kw)
        skips, x = [], image
        x = nn.relu(conv(self.widths[0], (3, 3), "stem", padding=1)(x))
        for i, f in enumerate(self.widths):
            skips.append(x)
            x = nn.relu(conv(f, (3, 3), f"down{i}", strides=(2, 2), padding=1)(x))
        context = jnp.mean(x, axis=(1, 2), keepdims=True)
        x = nn.relu(
            conv(self.widths[-1], (1, 1), "context")(jnp.concatenate([x, jnp.broadcast_to(context, x.shape)], axis=-1))
        )
        x = layers.ChannelDropout(0.1)(x, deterministic=not train)
        stages = list(enumerate(skips))[::-1]
        for i, skip in stages if pixels is None else stages[:-1]:
            _, h, w, _ = skip.shape
            x = layers.resize_bilinear(x, h, w, align_corners=True)
            x = nn.relu(conv(skip.shape[-1], (3, 3), f"up{i}", padding=1)(jnp.concatenate([x, skip], -1)))
        if pixels is not None:
            # The full-resolution stage at the pixels only: the 3 x 3 neighbourhoods of
            # the upsampled map and of the skip (an identity resampling) feed the same conv.
            b, n = pixels.shape
            _, h, w, c = skips[0].shape
            up = layers.bilinear_neighbourhoods(x, pixels, h, w, align_corners=True)
            near = layers.bilinear_neighbourhoods(skips[0], pixels, h, w, align_corners=True)
            x = jnp.concatenate([up, near], -1).reshape(b * n, 3, 3, -1)
            x = nn.relu(conv(c, (3, 3), "up0", padding="VALID")(x)).reshape(b, n, 1, c)
        x = conv(EMBEDDING_CHANNELS, (1, 1), "final")(x)
        x = jax.nn.log_softmax(x, axis=-1)
        return x if pixels is None else x[:, :, 0]


ENCODERS = {"pspnet": PSPNetEncoder, "light": LightEncoder}
