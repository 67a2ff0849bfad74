"""Building blocks that reproduce PyTorch's semantics exactly, as linear maps.

PyTorch's adaptive average pooling uses overlapping bins
``[floor(i L / s), ceil((i + 1) L / s))`` and its bilinear resampling has two
conventions (``align_corners`` False and True); ``jax.image.resize`` matches
neither. Both are separable linear maps along height and width, built here as
constant matrices for the static shapes and applied with one ``einsum``.
Images are NHWC.

:func:`dense` is the per-point layer of the fusion and the heads, in float32 or in
mixed precision (``compute_dtype="bfloat16"``).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

#: Precisions of the matrix products; parameters, losses and optimiser state stay float32.
COMPUTE_DTYPES = ("float32", "bfloat16")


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


def _bf16_product(a, b, dimension_numbers):
    return jax.lax.dot_general(
        a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), dimension_numbers, preferred_element_type=jnp.float32
    )


@jax.custom_vjp
def bfloat16_matmul(x, kernel):
    """``x @ kernel`` (``(..., K) @ (K, F)``) with bfloat16 operands and float32
    accumulation and result, in the forward and both backward products.

    XLA's CPU backend runs such products on the AMX / AVX-512-BF16 units where the
    processor has them (on the project's Xeon a 2,048 x 1,408 x 640 product took
    4.4 ms against 13.1 in float32); the default VJP of a mixed-precision product would fall back to
    float32 for the two backward products.
    """
    return _bf16_product(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))


def _bfloat16_matmul_fwd(x, kernel):
    # Zero-size arrays carry the input dtypes (residuals must be arrays).
    dtypes = (jnp.zeros((0,), x.dtype), jnp.zeros((0,), kernel.dtype))
    return bfloat16_matmul(x, kernel), (x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), dtypes)


def _bfloat16_matmul_bwd(residuals, g):
    x, kernel, (x_dtype, kernel_dtype) = residuals
    dx = _bf16_product(g, kernel, (((g.ndim - 1,), (1,)), ((), ())))
    dk = _bf16_product(x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1]), (((0,), (0,)), ((), ())))
    return dx.astype(x_dtype.dtype), dk.astype(kernel_dtype.dtype)


bfloat16_matmul.defvjp(_bfloat16_matmul_fwd, _bfloat16_matmul_bwd)


def _bfloat16_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``nn.Dense``'s ``dot_general`` in mixed precision (see :func:`bfloat16_matmul`)."""
    if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or rhs.ndim != 2:
        raise ValueError(f"the bfloat16 dense product handles (..., K) @ (K, F) only, got {dimension_numbers}")
    return bfloat16_matmul(lhs, rhs)


def bfloat16_is_fast() -> bool:
    """Whether bfloat16 products run faster than float32 here: on GPUs and TPUs, and
    on CPUs with AMX-BF16 or AVX-512-BF16 (read from ``/proc/cpuinfo``; False where
    it cannot be read). Elsewhere XLA emulates them, more slowly than float32."""
    if jax.default_backend() != "cpu":
        return True
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_compute_dtype(compute_dtype: str) -> str:
    """``"auto"`` -> ``"bfloat16"`` where :func:`bfloat16_is_fast`, else ``"float32"``;
    other values are checked and returned."""
    if compute_dtype == "auto":
        return "bfloat16" if bfloat16_is_fast() else "float32"
    check_compute_dtype(compute_dtype)
    return compute_dtype


def check_compute_dtype(compute_dtype: str) -> None:
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")


def dense(features: int, compute_dtype: str = "float32", **kwargs) -> nn.Dense:
    """A per-point dense layer (PyTorch ``Conv1d`` with kernel 1): ``nn.Dense`` in
    float32, or with its product in mixed precision for ``"bfloat16"``. The
    parameters (float32) and their names are the same either way."""
    check_compute_dtype(compute_dtype)
    if compute_dtype == "bfloat16":
        kwargs["dot_general"] = _bfloat16_dot_general
    return nn.Dense(features, **kwargs)
