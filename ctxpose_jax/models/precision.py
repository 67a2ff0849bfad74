"""The products of the networks' layers in float32 or in mixed precision
(``compute_dtype="bfloat16"``: bfloat16 operands, float32 accumulation and results, in the
forward and the gradient products): :func:`dense` is the per-point layer of the fusion and the
heads, :func:`conv` the encoders' convolution, :func:`channel_product` a 1 x 1 product.
Parameters, losses and optimiser state stay float32. Images are NHWC, kernels HWIO.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.utils import machine

#: Precisions of the matrix products; parameters, losses and optimiser state stay float32.
COMPUTE_DTYPES = ("float32", "bfloat16")


def _bf16_product(a, b, dimension_numbers):
    return jax.lax.dot_general(
        a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), dimension_numbers, preferred_element_type=jnp.float32
    )


def _rows_to_columns(a):
    """``a.reshape(-1, K).T``, ``(K, R)``, as a transposed copy.

    Written as reshape, transpose, reshape because XLA folds a plain transpose into
    the product it feeds, which then contracts the leading axis of both operands:
    for such products its CPU backend has no fast bfloat16 path (docs/speed.md).
    """
    a = a.reshape(-1, a.shape[-1])
    rows, k = a.shape
    return a.reshape(rows, 1, k).transpose(2, 0, 1).reshape(k, rows)


@jax.custom_vjp
def bfloat16_matmul(x, kernel):
    """``x @ kernel`` (``(..., K) @ (K, F)``) with bfloat16 operands and float32
    accumulation and result, in the forward and both gradient products.

    XLA's CPU backend runs such products on the AMX units where the
    processor has them (docs/speed.md); the default VJP of a mixed-precision product
    would fall back to float32 for the two backward products. The kernel gradient
    ``x^T g`` contracts the rows of both operands, which that fast path does not
    take, so ``x`` is transposed into a copy first (:func:`_rows_to_columns`).
    """
    return _bf16_product(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))


def _bfloat16_matmul_fwd(x, kernel):
    # Zero-size arrays carry the input dtypes (residuals must be arrays).
    dtypes = (jnp.zeros((0,), x.dtype), jnp.zeros((0,), kernel.dtype))
    return bfloat16_matmul(x, kernel), (x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), dtypes)


def _bfloat16_matmul_bwd(residuals, g):
    x, kernel, (x_dtype, kernel_dtype) = residuals
    dx = _bf16_product(g, kernel, (((g.ndim - 1,), (1,)), ((), ())))
    dk = _bf16_product(_rows_to_columns(x), g.reshape(-1, g.shape[-1]), (((1,), (0,)), ((), ())))
    return dx.astype(x_dtype.dtype), dk.astype(kernel_dtype.dtype)


bfloat16_matmul.defvjp(_bfloat16_matmul_fwd, _bfloat16_matmul_bwd)


def dense_product(x, kernel, compute_dtype: str = "float32"):
    """``x @ kernel`` (``(..., K) @ (K, F)``) as the per-point dense layers compute it:
    :func:`bfloat16_matmul` for ``"bfloat16"``, float32 otherwise."""
    check_compute_dtype(compute_dtype)
    return bfloat16_matmul(x, kernel) if compute_dtype == "bfloat16" else jnp.matmul(x, kernel)


def _bfloat16_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """``nn.Dense``'s ``dot_general`` in mixed precision (see :func:`bfloat16_matmul`)."""
    if dimension_numbers != (((lhs.ndim - 1,), (0,)), ((), ())) or rhs.ndim != 2:
        raise ValueError(f"the bfloat16 dense product handles (..., K) @ (K, F) only, got {dimension_numbers}")
    return bfloat16_matmul(lhs, rhs)


def bfloat16_is_fast(cpu_flags: frozenset[str] | None = None) -> bool:
    """Whether bfloat16 products run faster than float32 here: on GPUs and TPUs, and
    on CPUs with AMX-BF16 (``amx_bf16`` in ``/proc/cpuinfo``'s flags, or in
    ``cpu_flags`` where given; False where they cannot be read).

    AVX-512-BF16 alone does not count: without AMX, XLA's bfloat16 products are slower
    than its float32 ones (docs/speed.md).
    """
    if jax.default_backend() != "cpu":
        return True
    if cpu_flags is None:
        cpu_flags = machine.cpu_flags()
    return "amx_bf16" in cpu_flags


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


#: Convolutions with fewer input channels stay float32 under ``"bfloat16"``: for them
#: XLA's float32 convolution beats every bfloat16 form (docs/speed.md).
BFLOAT16_CONV_MIN_CHANNELS = 128


def _spatial_pads(padding, kernel_shape, strides, dilation, spatial_shape):
    if isinstance(padding, str):
        dilated = [(k - 1) * d + 1 for k, d in zip(kernel_shape, dilation, strict=True)]
        return jax.lax.padtype_to_pads(spatial_shape, dilated, strides, padding)
    return [tuple(int(v) for v in p) for p in padding]


def _float32_conv(x, kernel, strides, pads, dilation):
    return jax.lax.conv_general_dilated(
        x, kernel, strides, pads, rhs_dilation=dilation, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def _taps(x, kernel_hw, strides, pads, dilation):
    """The shifted, strided views of the zero-padded NHWC ``x`` that each kernel tap
    ``(i, j)`` multiplies, each ``(B, out_h, out_w, C)``, in row-major tap order."""
    (kh, kw), (sh, sw), (dh, dw) = kernel_hw, strides, dilation
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)))
    out_h = (xp.shape[1] - (kh - 1) * dh - 1) // sh + 1
    out_w = (xp.shape[2] - (kw - 1) * dw - 1) // sw + 1
    return [
        xp[:, i * dh : i * dh + (out_h - 1) * sh + 1 : sh, j * dw : j * dw + (out_w - 1) * sw + 1 : sw]
        for i in range(kh)
        for j in range(kw)
    ]


def _tap_conv(x, kernel, strides, pads, dilation):
    kh, kw, cin, cout = kernel.shape
    products = [
        bfloat16_matmul(tap, k)
        for tap, k in zip(_taps(x, (kh, kw), strides, pads, dilation), kernel.reshape(kh * kw, cin, cout), strict=True)
    ]
    return functools.reduce(jnp.add, products)


#: float32 convolutions with at least this many input channels take their kernel
#: gradient as a sum of tap products (:func:`float32_conv_general_dilated`).
FLOAT32_TAP_GRADIENT_MIN_CHANNELS = 64


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_with_tap_kernel_gradient(x, kernel, strides, pads, dilation):
    return _float32_conv(x, kernel, strides, pads, dilation)


def _conv_with_tap_kernel_gradient_fwd(x, kernel, strides, pads, dilation):
    return _float32_conv(x, kernel, strides, pads, dilation), (x, kernel)


def _conv_with_tap_kernel_gradient_bwd(strides, pads, dilation, residuals, g):
    x, kernel = residuals
    kh, kw, cin, cout = kernel.shape
    _, input_gradient = jax.vjp(lambda x: _float32_conv(x, kernel, strides, pads, dilation), x)
    rows = g.reshape(-1, cout)
    contract_rows = (((0,), (0,)), ((), ()))
    taps = _taps(x, (kh, kw), strides, pads, dilation)
    dk = jnp.stack([jax.lax.dot_general(t.reshape(-1, cin), rows, contract_rows) for t in taps])
    return input_gradient(g)[0], dk.reshape(kernel.shape)


_conv_with_tap_kernel_gradient.defvjp(_conv_with_tap_kernel_gradient_fwd, _conv_with_tap_kernel_gradient_bwd)


def _check_conv_arguments(lhs, rhs, dimension_numbers, feature_group_count, lhs_dilation, what: str):
    nhwc = lhs.ndim == 4 and rhs.ndim == 4
    spec = jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC")) if nhwc else None
    if not nhwc or (dimension_numbers is not None and dimension_numbers != spec):
        raise ValueError(f"the {what} convolution handles NHWC images and HWIO kernels only, got {lhs.shape}")
    if feature_group_count != 1 or any(d != 1 for d in (lhs_dilation or (1, 1))):
        raise ValueError(f"the {what} convolution handles ungrouped convolutions without input dilation only")


def float32_conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count=1,
    precision=None,
):
    """``lax.conv_general_dilated`` of an NHWC image and an HWIO kernel (as
    ``nn.Conv`` calls it) in float32: XLA's convolution and input gradient, and,
    from :data:`FLOAT32_TAP_GRADIENT_MIN_CHANNELS` input channels on, the kernel
    gradient as one product per tap, ``tap^T g`` (the same values to float32
    rounding).

    XLA's CPU kernel-gradient convolution is its slow part: the tap products are
    faster than it from about 48 input channels up and slower at 36 and below
    (docs/speed.md); the threshold of 64 keeps a margin.
    """
    _check_conv_arguments(lhs, rhs, dimension_numbers, feature_group_count, lhs_dilation, "float32")
    strides, dilation = tuple(window_strides), tuple(rhs_dilation or (1, 1))
    kh, kw, cin, _ = rhs.shape
    pads = tuple(_spatial_pads(padding, (kh, kw), strides, dilation, lhs.shape[1:3]))
    if cin < FLOAT32_TAP_GRADIENT_MIN_CHANNELS:
        return _float32_conv(lhs, rhs, strides, pads, dilation)
    return _conv_with_tap_kernel_gradient(lhs, rhs, strides, pads, dilation)


def bfloat16_conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count=1,
    precision=None,
):
    """``lax.conv_general_dilated`` of an NHWC image and an HWIO kernel (as
    ``nn.Conv`` calls it) in mixed precision: the sum over the kernel's taps of
    bfloat16 products of the shifted, strided image with the tap's ``(in, out)``
    matrix (:func:`bfloat16_matmul`, so the gradients are bfloat16 products too),
    accumulated in float32.

    XLA's CPU backend has no fast bfloat16 convolution, but its bfloat16 matrix
    products with float32 accumulation run on AMX (docs/speed.md has the timings).
    Convolutions with fewer than :data:`BFLOAT16_CONV_MIN_CHANNELS` input channels,
    which that does not speed up, run as float32 convolutions.
    """
    _check_conv_arguments(lhs, rhs, dimension_numbers, feature_group_count, lhs_dilation, "bfloat16")
    strides, dilation = tuple(window_strides), tuple(rhs_dilation or (1, 1))
    kh, kw, cin, _ = rhs.shape
    pads = tuple(_spatial_pads(padding, (kh, kw), strides, dilation, lhs.shape[1:3]))
    if cin < BFLOAT16_CONV_MIN_CHANNELS:
        return float32_conv_general_dilated(lhs, rhs, strides, pads, rhs_dilation=dilation)
    return _tap_conv(lhs, rhs, strides, pads, dilation).astype(lhs.dtype)


def conv(features: int, kernel_size, compute_dtype: str = "float32", **kwargs) -> nn.Conv:
    """An encoder convolution: ``nn.Conv`` with :func:`float32_conv_general_dilated`
    for ``"float32"`` or :func:`bfloat16_conv_general_dilated` for ``"bfloat16"``.
    The parameters (float32) and their names are the same either way."""
    check_compute_dtype(compute_dtype)
    kwargs["conv_general_dilated"] = (
        bfloat16_conv_general_dilated if compute_dtype == "bfloat16" else float32_conv_general_dilated
    )
    return nn.Conv(features, kernel_size, **kwargs)


class ConvWeights(nn.Module):
    """The parameters of an ``nn.Conv`` with a bias - ``kernel``
    ``(*kernel_size, in_features, features)`` (LeCun normal) and ``bias``
    ``(features,)`` (zeros) - under the same names, initialisers and rng order, for
    layers that apply them in another order of operations (:func:`conv_of_resize`).
    Checkpoints and imported weights fit either form."""

    features: int
    kernel_size: tuple[int, ...]

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (*self.kernel_size, in_features, self.features), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return kernel, bias


def channel_product(x, kernel, compute_dtype: str = "float32", in_channels: int | None = None):
    """``x @ kernel`` (``(..., K) @ (K, F)``) as an encoder convolution of
    ``in_channels`` input channels (default ``K``) runs its products: with
    :func:`bfloat16_matmul` for ``"bfloat16"`` from :data:`BFLOAT16_CONV_MIN_CHANNELS`
    input channels on, else in float32."""
    check_compute_dtype(compute_dtype)
    if kernel.ndim != 2 or x.shape[-1] != kernel.shape[0]:
        raise ValueError(f"x (..., K) and kernel (K, F) do not match: {x.shape} and {kernel.shape}")
    in_channels = kernel.shape[0] if in_channels is None else in_channels
    if compute_dtype == "bfloat16" and in_channels >= BFLOAT16_CONV_MIN_CHANNELS:
        return bfloat16_matmul(x, kernel)
    return jnp.matmul(x, kernel)
