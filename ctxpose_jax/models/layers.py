"""Building blocks that reproduce PyTorch's semantics exactly, as linear maps.

PyTorch's adaptive average pooling uses overlapping bins
``[floor(i L / s), ceil((i + 1) L / s))`` and its bilinear resampling has two
conventions (``align_corners`` False and True); ``jax.image.resize`` matches
neither. Both are separable linear maps along height and width, built here as
constant matrices for the static shapes and applied with one ``einsum``.
Images are NHWC.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax.numpy as jnp
import numpy as np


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


def separable(x: jnp.ndarray, rows: np.ndarray, cols: np.ndarray) -> jnp.ndarray:
    """Applies ``rows`` along height and ``cols`` along width of NHWC ``x``."""
    return jnp.einsum("ph,bhwc,qw->bpqc", jnp.asarray(rows, x.dtype), x, jnp.asarray(cols, x.dtype))


def adaptive_avg_pool(x: jnp.ndarray, size: int) -> jnp.ndarray:
    """PyTorch ``AdaptiveAvgPool2d((size, size))`` of NHWC ``x``."""
    _, h, w, _ = x.shape
    return separable(x, adaptive_pool_matrix(h, size), adaptive_pool_matrix(w, size))


def resize_bilinear(x: jnp.ndarray, height: int, width: int, align_corners: bool) -> jnp.ndarray:
    """PyTorch bilinear ``interpolate`` of NHWC ``x`` to ``(height, width)``."""
    _, h, w, _ = x.shape
    return separable(x, bilinear_matrix(h, height, align_corners), bilinear_matrix(w, width, align_corners))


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


class PointwiseMLP(nn.Module):
    """A stack of per-point dense layers with ReLU between (PyTorch ``Conv1d``
    with kernel 1); ``relu_last`` also applies ReLU after the last layer."""

    features: tuple[int, ...]
    relu_last: bool = True
    prefix: str = "dense"

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.features):
            x = nn.Dense(f, name=f"{self.prefix}{i}")(x)
            if i < len(self.features) - 1 or self.relu_last:
                x = nn.relu(x)
        return x
