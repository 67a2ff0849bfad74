"""Building blocks that reproduce PyTorch's semantics exactly, as linear maps.

PyTorch's adaptive average pooling uses overlapping bins
``[floor(i L / s), ceil((i + 1) L / s))`` and its bilinear resampling has two
conventions (``align_corners`` False and True); ``jax.image.resize`` matches
neither. Both are separable linear maps along height and width, built here as
constant matrices for the static shapes (:func:`separable`).
Images are NHWC.

:func:`conv_of_resize` is a convolution of a bilinear resize computed at the input's
resolution; its products, in float32 or mixed precision, come from
:mod:`ctxpose_jax.models.precision`.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.models import precision


def adaptive_pool_matrix(length: int, size: int) -> np.ndarray:
    """``(size, length)`` averaging matrix of PyTorch's ``AdaptiveAvgPool`` bins."""
    m = np.zeros((size, length), np.float32)
    for i in range(size):
        start, stop = (i * length) // size, math.ceil((i + 1) * length / size)
        m[i, start:stop] = 1.0 / (stop - start)
    return m


def bilinear_matrix(length_in: int, length_out: int, align_corners: bool) -> np.ndarray:
    """``(length_out, length_in)`` interpolation matrix of PyTorch's bilinear
    upsampling along one axis."""
    m = np.zeros((length_out, length_in), np.float32)
    for o in range(length_out):
        if align_corners:
            src = o * (length_in - 1) / (length_out - 1) if length_out > 1 else 0.0
        else:
            src = max((o + 0.5) * length_in / length_out - 0.5, 0.0)
        i0 = min(int(math.floor(src)), length_in - 1)
        i1 = min(i0 + 1, length_in - 1)
        frac = src - i0
        m[o, i0] += 1.0 - frac
        m[o, i1] += frac
    return m


def _by_matmul(x, rows, cols):
    b, h, w, c = x.shape
    p, q = rows.shape[0], cols.shape[0]
    batched = (((2,), (1,)), ((0,), (0,)))
    rows, cols = jnp.asarray(rows, x.dtype), jnp.asarray(cols, x.dtype)
    y = jax.lax.dot_general(jnp.broadcast_to(rows, (b, p, h)), x.reshape(b, h, w * c), batched)
    z = jax.lax.dot_general(jnp.broadcast_to(cols, (b * p, q, w)), y.reshape(b * p, w, c), batched)
    return z.reshape(b, p, q, c)


def _two_taps(m: np.ndarray):
    """``(index, weight)`` ``(rows, 2)`` of a matrix with at most two non-zeros
    per row, else None."""
    if np.any(np.count_nonzero(m, axis=1) > 2):
        return None
    index = np.zeros((len(m), 2), np.int32)
    weight = np.zeros((len(m), 2), np.float32)
    for o, row in enumerate(m):
        nonzero = np.flatnonzero(row)
        index[o, : len(nonzero)] = nonzero
        weight[o, : len(nonzero)] = row[nonzero]
    return index, weight


def _by_gather(x, rows, cols):
    (ri, rw), (ci, cw) = rows, cols
    y = x[:, ri[:, 0]] * rw[None, :, 0, None, None] + x[:, ri[:, 1]] * rw[None, :, 1, None, None]
    return y[:, :, ci[:, 0]] * cw[None, None, :, 0, None] + y[:, :, ci[:, 1]] * cw[None, None, :, 1, None]


def separable(x: jnp.ndarray, rows: np.ndarray, cols: np.ndarray) -> jnp.ndarray:
    """Applies ``rows`` ``(P, H)`` along height and ``cols`` ``(Q, W)`` along width
    of NHWC ``x`` -> ``(B, P, Q, C)``.

    A linear map, so its gradient is the map of the transposed matrices. Both
    directions run as batched matrix products, except that matrices with at most
    two non-zeros per row (bilinear resampling) are applied by gathering those
    two, which XLA's CPU backend runs faster than the products or one einsum
    (docs/speed.md).
    """
    rows, cols = np.asarray(rows, np.float32), np.asarray(cols, np.float32)
    taps = _two_taps(rows), _two_taps(cols)

    @jax.custom_vjp
    def apply(x):
        if taps[0] is not None and taps[1] is not None:
            return _by_gather(x, *taps)
        return _by_matmul(x, rows, cols)

    apply.defvjp(lambda x: (apply(x), None), lambda _, g: (_by_matmul(g, rows.T, cols.T),))
    return apply(x)


def adaptive_avg_pool(x: jnp.ndarray, size: int) -> jnp.ndarray:
    """PyTorch ``AdaptiveAvgPool2d((size, size))`` of NHWC ``x``."""
    _, h, w, _ = x.shape
    return separable(x, adaptive_pool_matrix(h, size), adaptive_pool_matrix(w, size))


def resize_bilinear(x: jnp.ndarray, height: int, width: int, align_corners: bool) -> jnp.ndarray:
    """PyTorch bilinear ``interpolate`` of NHWC ``x`` to ``(height, width)``."""
    _, h, w, _ = x.shape
    return separable(x, bilinear_matrix(h, height, align_corners), bilinear_matrix(w, width, align_corners))


def _bilinear_taps(length_in: int, length_out: int, align_corners: bool, pad: int):
    """Each output position's two source indices and weights, for positions
    ``-pad .. length_out + pad - 1`` (outside the map: weight 0, zero padding)."""
    return _two_taps(np.pad(bilinear_matrix(length_in, length_out, align_corners), ((pad, pad), (0, 0))))


def bilinear_neighbourhoods(x, pixels, height: int, width: int, align_corners: bool, size: int = 3):
    """The ``size x size`` neighbourhoods of chosen pixels in the bilinear resize
    of NHWC ``x`` to ``(height, width)`` (:func:`resize_bilinear`), zero outside
    the resized map, without computing the resized map.

    ``pixels`` ``(B, N)`` are flat row-major indices into ``height x width``.
    Returns ``(B, N, size, size, C)``: what a ``size x size`` convolution with
    ``size // 2`` zero padding reads at those pixels. Each value is a weighted sum
    of at most 4 source pixels, so the cost grows with ``N``, not with the map.
    """
    b, h, w, c = x.shape
    if pixels.ndim != 2 or pixels.shape[0] != b:
        raise ValueError(f"pixels must be (B, N) with B = {b}, got {pixels.shape}")
    pad = size // 2
    offsets = jnp.arange(size)
    rows = (pixels // width)[..., None] + offsets  # index into the padded tables
    cols = (pixels % width)[..., None] + offsets
    row_index, row_weight = (jnp.asarray(t)[rows] for t in _bilinear_taps(h, height, align_corners, pad))
    col_index, col_weight = (jnp.asarray(t)[cols] for t in _bilinear_taps(w, width, align_corners, pad))
    # (B, N, size, size, 2, 2): source pixel and weight of each tap's 4 corners.
    flat = row_index[:, :, :, None, :, None] * w + col_index[:, :, None, :, None, :]
    weight = row_weight[:, :, :, None, :, None] * col_weight[:, :, None, :, None, :]
    n = pixels.shape[1]
    corners = jnp.take_along_axis(x.reshape(b, h * w, c), flat.reshape(b, -1, 1), axis=1)
    corners = corners.reshape(b, n, size, size, 2, 2, c)
    return jnp.einsum("bnijuv,bnijuvc->bnijc", weight.astype(x.dtype), corners)


class PReLU(nn.Module):
    """PyTorch ``PReLU()`` with one shared slope, initialised to 0.25."""

    @nn.compact
    def __call__(self, x):
        slope = self.param("slope", lambda key: jnp.full((), 0.25, jnp.float32))
        return jnp.where(x >= 0, x, slope * x)


class ChannelDropout(nn.Module):
    """PyTorch ``Dropout2d``: zeroes whole channels of NHWC maps with rate ``rate``.

    Needs a ``'dropout'`` rng when ``deterministic`` is False.
    """

    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        return nn.Dropout(self.rate, broadcast_dims=(1, 2))(x, deterministic=deterministic)


def conv_of_resize(x, kernel, bias, height: int, width: int, align_corners: bool, compute_dtype: str = "float32"):
    """The ``k x k`` convolution (odd ``k``, stride 1, zero padding ``k // 2``) with
    ``kernel`` ``(k, k, C, F)`` and ``bias`` ``(F,)`` of the bilinear resize
    (:func:`resize_bilinear`) of NHWC ``x`` ``(B, h, w, C)`` to ``(height, width)``
    -> ``(B, height, width, F)``.

    Computed in the other order: both the resize and each kernel tap's channel
    product are linear and act on different axes, so they commute; the ``k^2`` tap
    products ``x @ kernel[i, j]`` run as one ``(C, k^2 F)`` product at ``x``'s
    resolution (:func:`ctxpose_jax.models.precision.channel_product`), are resized, and summed at their shifts.
    The values are those of ``conv(resize(x))`` to float32 rounding; the products
    cost ``h w / (height width)`` as much (a quarter for the decoder's x2 stages).
    """
    b, h, w, c = x.shape
    if kernel.ndim != 4 or kernel.shape[0] != kernel.shape[1] or kernel.shape[0] % 2 == 0 or kernel.shape[2] != c:
        raise ValueError(f"kernel must be (k, k, {c}, F) with odd k for x {x.shape}, got {kernel.shape}")
    k, f = kernel.shape[0], kernel.shape[3]
    if bias.shape != (f,):
        raise ValueError(f"bias must be ({f},), got {bias.shape}")
    taps = precision.channel_product(x, kernel.transpose(2, 0, 1, 3).reshape(c, k * k * f), compute_dtype)
    taps = resize_bilinear(taps, height, width, align_corners)
    pad = k // 2
    taps = jnp.pad(taps, ((0, 0), (pad, pad), (pad, pad), (0, 0))).reshape(
        b, height + 2 * pad, width + 2 * pad, k * k, f
    )
    y = functools.reduce(
        jnp.add, [taps[:, i : i + height, j : j + width, i * k + j] for i in range(k) for j in range(k)]
    )
    return y + bias
