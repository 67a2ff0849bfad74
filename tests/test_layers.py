import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_cost import flops

from ctxpose_jax.models import colour_encoder, layers, precision


def rel(a, b):
    return float(jnp.linalg.norm(jnp.ravel(a - b)) / jnp.linalg.norm(jnp.ravel(b)))


def einsum_separable(x, rows, cols):
    return jnp.einsum("ph,bhwc,qw->bpqc", jnp.asarray(rows), x, jnp.asarray(cols))


@pytest.mark.parametrize(
    "rows, cols",
    [
        (layers.bilinear_matrix(9, 18, True), layers.bilinear_matrix(7, 14, True)),  # gathered
        (layers.bilinear_matrix(9, 20, False), layers.bilinear_matrix(7, 3, False)),  # downsampling: gathered
        (layers.adaptive_pool_matrix(9, 3), layers.adaptive_pool_matrix(7, 2)),  # dense: matrix products
    ],
)
def test_separable_map_and_its_gradient(rows, cols):
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 9, 7, 5)), jnp.float32)
    f = jax.jit(lambda x: layers.separable(x, rows, cols))
    np.testing.assert_allclose(f(x), einsum_separable(x, rows, cols), atol=1e-5)
    # The gradient is the map of the transposed matrices.
    g = jnp.asarray(np.random.default_rng(1).standard_normal(f(x).shape), jnp.float32)
    np.testing.assert_allclose(jax.vjp(f, x)[1](g)[0], einsum_separable(g, rows.T, cols.T), atol=1e-5)
    # Batched with vmap like any other function.
    np.testing.assert_allclose(jax.vmap(f)(x[:, None])[:, 0], f(x), atol=1e-6)


@pytest.mark.parametrize("align_corners", [True, False])
def test_bilinear_neighbourhoods_read_the_resized_map(align_corners):
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((2, 6, 5, 3)), jnp.float32)
    h, w = 12, 10
    pixels = (
        jnp.asarray(rng.integers(0, h * w, (2, 20)), jnp.int32)
        .at[0, :4]
        .set(jnp.array([0, w - 1, h * w - w, h * w - 1]))
    )
    got = jax.jit(lambda x, p: layers.bilinear_neighbourhoods(x, p, h, w, align_corners))(x, pixels)
    padded = np.pad(np.asarray(layers.resize_bilinear(x, h, w, align_corners)), ((0, 0), (1, 1), (1, 1), (0, 0)))
    r, c = np.divmod(np.asarray(pixels), w)
    want = np.array(
        [
            [[[padded[b, r[b, n] + i, c[b, n] + j] for j in range(3)] for i in range(3)] for n in range(20)]
            for b in range(2)
        ]
    )
    assert got.shape == (2, 20, 3, 3, 3)
    np.testing.assert_allclose(got, want, atol=1e-6)  # corners included: zero outside the map
    with pytest.raises(ValueError, match="pixels must be"):
        layers.bilinear_neighbourhoods(x, pixels[0], h, w, align_corners)


@pytest.mark.parametrize(
    "cin, kernel, stride, dilation, padding",
    [
        (128, 3, 1, 1, ((1, 1), (1, 1))),
        (128, 3, 2, 1, "SAME"),
        (160, 3, 1, 2, ((2, 2), (2, 2))),
        (128, 1, 1, 1, "SAME"),
        (128, 1, 2, 1, "VALID"),
    ],
)
def test_bfloat16_convolution_matches_float32(cin, kernel, stride, dilation, padding):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((2, 9, 11, cin)), jnp.float32)
    kwargs = dict(strides=(stride, stride), padding=padding, kernel_dilation=(dilation, dilation))
    f32, bf16 = nn.Conv(16, (kernel, kernel), **kwargs), precision.conv(16, (kernel, kernel), "bfloat16", **kwargs)
    params = f32.init(jax.random.key(0), x)
    assert jax.tree.map(jnp.shape, bf16.init(jax.random.key(0), x)) == jax.tree.map(jnp.shape, params)
    a, b = f32.apply(params, x), jax.jit(bf16.apply)(params, x)
    assert b.shape == a.shape and b.dtype == jnp.float32
    assert rel(b, a) < 1e-2
    loss = lambda m: lambda p, x: jnp.sum(jnp.sin(m.apply(p, x)))
    for ga, gb in zip(
        jax.grad(loss(f32), argnums=(0, 1))(params, x),
        jax.jit(jax.grad(loss(bf16), argnums=(0, 1)))(params, x),
        strict=True,
    ):
        for la, lb in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
            assert lb.dtype == jnp.float32 and rel(lb, la) < 2e-2


def test_bfloat16_convolution_keeps_few_channels_in_float32():
    x = jnp.asarray(np.random.default_rng(4).standard_normal((1, 8, 8, precision.BFLOAT16_CONV_MIN_CHANNELS - 1)))
    f32, bf16 = nn.Conv(4, (3, 3)), precision.conv(4, (3, 3), "bfloat16")
    params = f32.init(jax.random.key(0), x)
    np.testing.assert_array_equal(bf16.apply(params, x), f32.apply(params, x))
    with pytest.raises(ValueError, match="ungrouped"):
        precision.conv(4, (3, 3), "bfloat16", feature_group_count=3).init(jax.random.key(0), x[..., :126])
    with pytest.raises(ValueError, match="compute_dtype must be"):
        precision.conv(4, (3, 3), "float16")


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU's flags decide on CPUs only")
def test_bfloat16_is_fast_needs_amx_not_avx512_bf16():
    # AVX-512-BF16 without AMX runs XLA's bfloat16 products slower than float32 ones.
    assert precision.bfloat16_is_fast(frozenset({"avx2", "avx512f", "amx_tile", "amx_bf16"}))
    assert not precision.bfloat16_is_fast(frozenset({"avx2", "avx512f", "avx512_bf16", "avx512_fp16"}))
    assert not precision.bfloat16_is_fast(frozenset())
    assert precision.resolve_compute_dtype("auto") == ("bfloat16" if precision.bfloat16_is_fast() else "float32")


@pytest.mark.parametrize(
    "cin, kernel, stride, dilation, padding",
    [(64, 3, 1, 1, "SAME"), (64, 3, 2, 1, ((1, 1), (1, 1))), (72, 3, 1, 2, ((2, 2), (2, 2))), (64, 1, 2, 1, "VALID")],
)
def test_float32_convolution_with_tap_kernel_gradient_matches_xla(cin, kernel, stride, dilation, padding):
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.standard_normal((2, 9, 11, cin)), jnp.float32)
    kwargs = dict(strides=(stride, stride), padding=padding, kernel_dilation=(dilation, dilation))
    xla, ours = nn.Conv(8, (kernel, kernel), **kwargs), precision.conv(8, (kernel, kernel), **kwargs)
    params = xla.init(jax.random.key(0), x)
    np.testing.assert_array_equal(jax.jit(ours.apply)(params, x), xla.apply(params, x))  # XLA's forward
    loss = lambda m: lambda p, x: jnp.sum(jnp.sin(m.apply(p, x)))
    grad = lambda m: jax.jit(jax.grad(loss(m), argnums=(0, 1)))
    for a, b in zip(jax.tree.leaves(grad(xla)(params, x)), jax.tree.leaves(grad(ours)(params, x)), strict=True):
        assert b.dtype == jnp.float32 and rel(b, a) < 1e-5
    # Batched over an outer axis of images (vmap through the custom gradient).
    many = jnp.stack([x, 2 * x])
    per = jax.vmap(lambda x: grad(ours)(params, x)[0])(many)
    for i in range(2):
        for a, b in zip(jax.tree.leaves(grad(xla)(params, many[i])[0]), jax.tree.leaves(per), strict=True):
            assert rel(b[i], a) < 1e-5
    # The kernel gradient is products, not a third convolution (forward and input gradient).
    hlo = lambda m: jax.jit(jax.grad(loss(m), argnums=(0, 1))).lower(params, x).as_text()
    assert hlo(xla).count("stablehlo.convolution") == 3 and hlo(ours).count("stablehlo.convolution") == 2


def test_float32_convolution_below_the_threshold_is_xla_s_and_checks_its_input():
    x = jnp.asarray(
        np.random.default_rng(8).standard_normal((1, 8, 8, precision.FLOAT32_TAP_GRADIENT_MIN_CHANNELS - 1))
    )
    xla, ours = nn.Conv(4, (3, 3)), precision.conv(4, (3, 3))
    params = xla.init(jax.random.key(0), x)
    loss = lambda m: lambda p: jnp.sum(m.apply(p, x) ** 2)
    # forward and kernel gradient both XLA's convolutions
    assert jax.jit(jax.grad(loss(ours))).lower(params).as_text().count("stablehlo.convolution") == 2
    np.testing.assert_array_equal(
        jax.grad(loss(ours))(params)["params"]["kernel"], jax.grad(loss(xla))(params)["params"]["kernel"]
    )
    with pytest.raises(ValueError, match="float32 convolution handles ungrouped"):
        precision.conv(4, (3, 3), feature_group_count=3).init(jax.random.key(0), x[..., :6])
    with pytest.raises(ValueError, match="NHWC images"):
        precision.float32_conv_general_dilated(x[0], jnp.zeros((3, 3, 63, 4)), (1, 1), "SAME")


@pytest.mark.parametrize("name", sorted(colour_encoder.ENCODERS))
def test_encoder_at_pixels_equals_the_full_map_there(name):
    rng = np.random.default_rng(5)
    image = jnp.asarray(rng.standard_normal((2, 16, 24, 3)), jnp.float32)
    pixels = jnp.asarray(rng.integers(0, 16 * 24, (2, 30)), jnp.int32).at[:, :2].set(jnp.array([0, 16 * 24 - 1]))
    encoder = colour_encoder.ENCODERS[name]()
    params = jax.jit(encoder.init)(jax.random.key(0), image)
    at = jax.jit(lambda p: encoder.apply(p, image, pixels=pixels))
    full = jax.jit(lambda p: colour_encoder.embedding_at_pixels(encoder.apply(p, image), pixels))
    assert at(params).shape == (2, 30, colour_encoder.EMBEDDING_CHANNELS)
    np.testing.assert_allclose(at(params), full(params), atol=1e-5)
    with pytest.raises(ValueError, match="pixels must be"):
        encoder.apply(params, image, pixels=pixels[0])


def test_upsample_block_at_pixels_has_the_full_maps_gradients():
    rng = np.random.default_rng(6)
    x = jnp.asarray(rng.standard_normal((2, 5, 6, 4)), jnp.float32)
    pixels = jnp.asarray(rng.integers(0, 10 * 12, (2, 25)), jnp.int32).at[:, :2].set(jnp.array([0, 119]))
    block = colour_encoder.UpsampleBlock(3)
    params = block.init(jax.random.key(0), x)
    full = lambda p, x: colour_encoder.embedding_at_pixels(block.apply(p, x), pixels)
    at = lambda p, x: block.apply(p, x, pixels)
    np.testing.assert_allclose(at(params, x), full(params, x), atol=1e-5)
    grad = lambda f: jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(f(p, x))), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree.leaves(grad(full)), jax.tree.leaves(grad(at)), strict=True):
        np.testing.assert_allclose(b, a, atol=1e-5)


def test_bfloat16_kernel_gradient_is_a_bfloat16_product_not_contracting_rows_of_both():
    x = jnp.asarray(np.random.default_rng(0).standard_normal((4, 8, 24)), jnp.float32)
    k = jnp.asarray(np.random.default_rng(1).standard_normal((24, 16)), jnp.float32)
    grad = jax.jit(jax.grad(lambda k, x: jnp.sum(jnp.cos(precision.bfloat16_matmul(x, k))), argnums=0))
    # The rounding is the forward's (bfloat16 operands), the sum float32: to accumulation order.
    xb, kb = (a.astype(jnp.bfloat16).astype(jnp.float32) for a in (x, k))
    g = -jnp.sin(xb @ kb).astype(jnp.bfloat16).astype(jnp.float32)
    np.testing.assert_allclose(grad(k, x), xb.reshape(-1, 24).T @ g.reshape(-1, 16), rtol=1e-5, atol=1e-5)
    # Every product of the gradient is a bfloat16 one (the kernel gradient included) ...
    lowered = grad.lower(k, x).as_text()
    products = re.findall(r"stablehlo.dot_general.*?:\s*\(([^)]*)\)", lowered)
    assert products and all("bf16" in p and "f32" not in p for p in products), products
    # ... and after XLA's optimisation none contracts the leading axis of both operands
    # (XLA's CPU backend has no fast bfloat16 path for that form: docs/speed.md).
    optimised = grad.lower(k, x).compile().as_text()
    assert "dot(" in optimised
    assert not re.search(r"lhs_contracting_dims=\{0\}, rhs_contracting_dims=\{0\}", optimised)


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_fused_dense_is_a_dense_layer_on_the_concatenated_features(compute_dtype):
    from ctxpose_jax.models import fusion

    rng = np.random.default_rng(3)
    features = fusion.FusedFeatures(
        jnp.asarray(rng.standard_normal((2, 5, 6)), jnp.float32), jnp.asarray(rng.standard_normal((2, 4)), jnp.float32)
    )
    assert features.size == 10 and features.concatenated().shape == (2, 5, 10)
    fused, plain = fusion.FusedDense(7, compute_dtype), precision.dense(7, compute_dtype)
    params = fused.init(jax.random.key(0), features)
    # The same parameter tree and initial values as the dense layer it replaces.
    reference = plain.init(jax.random.key(0), features.concatenated())
    assert jax.tree.structure(params) == jax.tree.structure(reference)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)
    tol = 1e-6 if compute_dtype == "float32" else 2e-2
    out = jax.jit(fused.apply)(params, features)
    np.testing.assert_allclose(out, plain.apply(params, features.concatenated()), rtol=tol, atol=tol)
    loss = lambda p, f, module, concat: jnp.sum(jnp.sin(module.apply(p, f.concatenated() if concat else f)))
    ours = jax.grad(loss, argnums=(0, 1))(params, features, fused, False)
    theirs = jax.grad(loss, argnums=(0, 1))(params, features, plain, True)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs), strict=True):
        assert rel(a, b) < tol * 10
    index = jnp.array([4, 1])
    picked = features.at_points(index)
    np.testing.assert_array_equal(picked.concatenated()[:, 0], features.concatenated()[jnp.arange(2), index])
    batched = jax.vmap(fused.apply, in_axes=(None, 0))(params, jax.tree.map(lambda a: jnp.stack([a, a]), features))
    np.testing.assert_allclose(batched[1], out, rtol=1e-6, atol=1e-6)


def _conv_after_resize(x, kernel, bias, height, width, align_corners):
    x = layers.resize_bilinear(x, height, width, align_corners)
    pad = kernel.shape[0] // 2
    y = jax.lax.conv_general_dilated(
        x,
        kernel,
        (1, 1),
        ((pad, pad), (pad, pad)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=jax.lax.Precision.HIGHEST,
    )
    return y + bias


@pytest.mark.parametrize("k, size, align_corners", [(3, (10, 12), True), (1, (7, 9), False), (5, (8, 5), True)])
def test_conv_of_resize_is_the_conv_of_the_resized_map_with_its_gradients(k, size, align_corners):
    rng = np.random.default_rng(k)
    x = jnp.asarray(rng.standard_normal((2, 5, 6, 4)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((k, k, 4, 3)), jnp.float32)
    bias = jnp.asarray(rng.standard_normal(3), jnp.float32)
    ours = jax.jit(lambda x, kernel, bias: layers.conv_of_resize(x, kernel, bias, *size, align_corners))
    reference = lambda x, kernel, bias: _conv_after_resize(x, kernel, bias, *size, align_corners)
    np.testing.assert_allclose(ours(x, kernel, bias), reference(x, kernel, bias), rtol=1e-5, atol=1e-5)
    loss = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(jnp.sin(f(*a))), argnums=(0, 1, 2)))(x, kernel, bias)
    for a, b in zip(loss(reference), loss(ours), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)
    batched = jax.vmap(lambda x: ours(x[None], kernel, bias)[0])(x)
    np.testing.assert_allclose(batched, ours(x, kernel, bias), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="kernel must be"):
        layers.conv_of_resize(x, kernel[..., :3, :], bias, *size, align_corners)
    with pytest.raises(ValueError, match="odd k"):
        layers.conv_of_resize(x, jnp.zeros((2, 2, 4, 3)), bias, *size, align_corners)
    with pytest.raises(ValueError, match="bias must be"):
        layers.conv_of_resize(x, kernel, bias[:2], *size, align_corners)


def test_conv_of_resize_in_bfloat16_is_close_and_uses_bfloat16_products():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((2, 4, 4, 128)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((3, 3, 128, 8)) / 30, jnp.float32)
    bias = jnp.zeros(8, jnp.float32)
    f = jax.jit(lambda x: layers.conv_of_resize(x, kernel, bias, 8, 8, True, "bfloat16"))
    y = f(x)
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, _conv_after_resize(x, kernel, bias, 8, 8, True), atol=0.05)
    assert "bf16" in f.lower(x).as_text()


def test_channel_product_checks_shapes_and_keeps_few_channels_in_float32():
    x = jnp.ones((2, 3, 64), jnp.float32)
    assert (
        "bf16" not in jax.jit(lambda x: precision.channel_product(x, jnp.ones((64, 4)), "bfloat16")).lower(x).as_text()
    )
    assert (
        "bf16" in jax.jit(lambda x: precision.channel_product(x, jnp.ones((64, 4)), "bfloat16", 128)).lower(x).as_text()
    )
    with pytest.raises(ValueError, match="do not match"):
        precision.channel_product(x, jnp.ones((63, 4)))


def test_conv_weights_are_nn_conv_parameters():
    x = jnp.ones((1, 6, 6, 5), jnp.float32)
    conv = nn.Conv(7, (3, 3)).init(jax.random.key(4), x)
    weights = precision.ConvWeights(7, (3, 3)).init(jax.random.key(4), 5)
    assert jax.tree.map(jnp.shape, conv) == jax.tree.map(jnp.shape, weights)
    for a, b in zip(jax.tree.leaves(conv), jax.tree.leaves(weights), strict=True):
        np.testing.assert_array_equal(a, b)


class _ResizeThenConv(nn.Module):
    """UpsampleBlock in the reference's order of operations."""

    features: int

    @nn.compact
    def __call__(self, x):
        _, h, w, _ = x.shape
        x = layers.resize_bilinear(x, 2 * h, 2 * w, align_corners=True)
        return layers.PReLU(name="prelu")(nn.Conv(self.features, (3, 3), padding=1, name="conv")(x))


class _ConcatenateThenConv(nn.Module):
    """PyramidPooling in the reference's order of operations."""

    features: int

    @nn.compact
    def __call__(self, x):
        _, h, w, c = x.shape
        priors = [
            layers.resize_bilinear(
                nn.Conv(c, (1, 1), use_bias=False, name=f"stage{i}")(layers.adaptive_avg_pool(x, s)), h, w, False
            )
            for i, s in enumerate((1, 2, 3, 6))
        ]
        return nn.relu(nn.Conv(self.features, (1, 1), name="bottleneck")(jnp.concatenate(priors + [x], -1)))


@pytest.mark.parametrize(
    "ours, reference, shape",
    [
        (colour_encoder.UpsampleBlock(16), _ResizeThenConv(16), (2, 5, 6, 8)),
        (colour_encoder.PyramidPooling(features=16), _ConcatenateThenConv(16), (2, 7, 9, 8)),
    ],
    ids=["upsample", "pyramid_pooling"],
)
def test_decoder_blocks_are_the_reference_order_of_operations(ours, reference, shape):
    x = jnp.asarray(np.random.default_rng(8).standard_normal(shape), jnp.float32)
    params, reference_params = ours.init(jax.random.key(1), x), reference.init(jax.random.key(1), x)
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, reference_params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(reference_params), strict=True):
        np.testing.assert_array_equal(a, b)
    params = jax.tree.map(lambda p: p + 0.1 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), params)  # non-zero bias
    np.testing.assert_allclose(jax.jit(ours.apply)(params, x), reference.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda m: jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree.leaves(loss(reference)), jax.tree.leaves(loss(ours)), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)


def test_decoder_blocks_cost_less_than_the_reference_order_at_pspnet_widths():
    for ours, reference, shape, ratio in [
        (colour_encoder.UpsampleBlock(256), _ResizeThenConv(256), (1, 15, 15, 1024), 0.3),
        (colour_encoder.PyramidPooling(), _ConcatenateThenConv(1024), (1, 15, 15, 512), 0.3),
    ]:
        x = jax.ShapeDtypeStruct(shape, jnp.float32)
        params = jax.eval_shape(ours.init, jax.random.key(0), x)
        assert flops(ours.apply, params, x) < ratio * flops(reference.apply, params, x)
