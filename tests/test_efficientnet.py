"""The ImageNet-pretrained EfficientNet-Lite0: the ``.pth`` reader, the network against
PyTorch's forward of the same file, and a photograph classified as what it shows."""

import io
import math
import pickle
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import GOLDEN

from ctxpose_jax.models import efficientnet
from ctxpose_jax.utils import pth_reader

CAT_CLASSES = set(range(281, 286))  # ImageNet's tabby, tiger, Persian, Siamese and Egyptian cats


@pytest.fixture(scope="module")
def state_dict():
    return pth_reader.read_state_dict(efficientnet.weights_file("lite0"))


@pytest.fixture(scope="module")
def classifier(state_dict):
    params = efficientnet.params_from_state_dict(state_dict, "lite0")
    net = efficientnet.EfficientNetLite("lite0", outputs=(), classify=True)
    return jax.jit(lambda x: net.apply(params, efficientnet.normalise(x))[-1])


@pytest.fixture(scope="module")
def golden():
    return dict(np.load(GOLDEN / "efficientnet_lite0_chelsea.npz"))


def test_reader_gives_the_state_dict(state_dict):
    assert len(state_dict) == 296 and sum(v.size for v in state_dict.values()) == 4_694_073
    assert state_dict["_conv_stem.weight"].shape == (32, 3, 3, 3) and state_dict["_fc.weight"].shape == (1000, 1280)
    assert state_dict["_bn0.num_batches_tracked"].dtype == np.int64
    assert [s.out_channels for s in efficientnet.block_specs("lite0")] == [16, 24, 24, 40, 40, 80, 80, 80, 112, 112,
                                                                            112, 192, 192, 192, 192, 320]  # fmt: skip


def test_the_stored_crop_is_classified_as_pytorch_does_and_as_a_cat(classifier, golden):
    logits = np.asarray(classifier(golden["image"][None]))[0]
    np.testing.assert_allclose(logits, golden["logits"], atol=2e-3 * np.abs(golden["logits"]).max())
    top5 = np.argsort(-logits)[:5]
    assert top5[0] == np.argmax(golden["logits"]) and len(CAT_CLASSES & set(top5.tolist())) >= 3, top5


def test_chelsea_is_a_cat_and_coffee_an_espresso(classifier):
    skimage = pytest.importorskip("skimage.data")
    for name, expected in (("chelsea", CAT_CLASSES), ("coffee", {967})):
        image = getattr(skimage, name)()
        crop = centre_crop(image, 224)
        probabilities = np.asarray(jax.nn.softmax(classifier(crop[None])[0]))
        top5 = set(np.argsort(-probabilities)[:5].tolist())
        assert expected & top5, (name, sorted(top5))


def centre_crop(image, size):
    import cv2

    h, w = image.shape[:2]
    scale = size / min(h, w)
    resized = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    y0, x0 = (resized.shape[0] - size) // 2, (resized.shape[1] - size) // 2
    return resized[y0 : y0 + size, x0 : x0 + size]


def test_features_have_the_stage_strides_and_work_under_jit_and_batches():
    params = efficientnet.pretrained_params("lite0")
    net = efficientnet.EfficientNetLite("lite0", outputs=(2, 4, 10, 15))
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 96, 128, 3)), jnp.float32)
    features = jax.jit(net.apply)(params, x)
    assert [f.shape for f in features] == [(3, 24, 32, 24), (3, 12, 16, 40), (3, 6, 8, 112), (3, 3, 4, 320)]
    single = jax.jit(net.apply)(params, x[1:2])
    for a, b in zip(features, single, strict=True):
        np.testing.assert_allclose(a[1:2], b, atol=1e-4)
    with pytest.raises(ValueError, match="x must be"):
        net.apply(params, x[..., :2])
    with pytest.raises(ValueError, match="outputs"):
        efficientnet.EfficientNetLite("lite0", outputs=(16,)).apply(params, x)


def test_bad_files_and_state_dicts_are_refused_by_name(tmp_path, state_dict):
    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    path = tmp_path / "evil.pth"
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps({"w": Evil()}, protocol=2))
    path.write_bytes(buffer.getvalue())
    with pytest.raises(pth_reader.PthFormatError, match="refusing global (builtins|__builtin__).print"):
        pth_reader.read_state_dict(path)
    (tmp_path / "plain.pth").write_bytes(b"not a pickle at all")
    with pytest.raises(pth_reader.PthFormatError, match="plain.pth: not a PyTorch file"):
        pth_reader.read_state_dict(tmp_path / "plain.pth")
    with pytest.raises(pth_reader.PthFormatError, match="missing.pth: cannot read"):
        pth_reader.read_state_dict(tmp_path / "missing.pth")
    broken = dict(state_dict)
    broken.pop("_blocks.3._depthwise_conv.weight")
    with pytest.raises(efficientnet.PretrainedWeightsError, match="_blocks.3._depthwise_conv.weight"):
        efficientnet.params_from_state_dict(broken)
    wrong = dict(state_dict, **{"_blocks.3._project_conv.weight": np.zeros((41, 144, 1, 1), np.float32)})
    with pytest.raises(efficientnet.PretrainedWeightsError, match=r"_project_conv.weight has shape \(41, 144, 1, 1\)"):
        efficientnet.params_from_state_dict(wrong)
    wrong = dict(state_dict, **{"_blocks.3._depthwise_conv.weight": np.zeros((144, 1, 3, 3), np.float32)})
    with pytest.raises(efficientnet.PretrainedWeightsError, match="block3_depthwise.kernel has shape"):
        efficientnet.params_from_state_dict(wrong)
    with pytest.raises(ValueError, match="unknown EfficientNet variant"):
        efficientnet.block_specs("b7")


def torch_forward(state, image):
    """EfficientNet-Lite's forward written with PyTorch's functional operations on the raw
    state dict: TensorFlow "SAME" padding, batch norm in inference mode (epsilon 1e-3)."""
    import torch
    import torch.nn.functional as F

    tensors = {k: torch.from_numpy(np.array(v)) for k, v in state.items()}

    def same(x, kernel, stride):
        pads = []
        for size in (x.shape[3], x.shape[2]):
            total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
            pads += [total // 2, total - total // 2]
        return F.pad(x, pads)

    def conv_bn(x, conv, bn, stride=1, groups=1, relu=True):
        weight = tensors[f"{conv}.weight"]
        x = F.conv2d(same(x, weight.shape[-1], stride), weight, stride=stride, groups=groups)
        x = F.batch_norm(x, tensors[f"{bn}.running_mean"], tensors[f"{bn}.running_var"], tensors[f"{bn}.weight"],
                         tensors[f"{bn}.bias"], training=False, eps=1e-3)  # fmt: skip
        return F.relu6(x) if relu else x

    x = (torch.from_numpy(np.asarray(image, np.float32)).permute(0, 3, 1, 2) - 127.0) / 128.0
    with torch.no_grad():
        x = conv_bn(x, "_conv_stem", "_bn0", stride=2)
        for i, spec in enumerate(efficientnet.block_specs("lite0")):
            b, inputs = f"_blocks.{i}", x
            if spec.expansion != 1:
                x = conv_bn(x, f"{b}._expand_conv", f"{b}._bn0")
            x = conv_bn(x, f"{b}._depthwise_conv", f"{b}._bn1", spec.stride, groups=x.shape[1])
            x = conv_bn(x, f"{b}._project_conv", f"{b}._bn2", relu=False)
            if spec.stride == 1 and spec.in_channels == spec.out_channels:
                x = x + inputs
        x = conv_bn(x, "_conv_head", "_bn1").mean(dim=(2, 3))
        return F.linear(x, tensors["_fc.weight"], tensors["_fc.bias"]).numpy()


def test_matches_pytorch_forward_of_the_same_file(state_dict, classifier, golden):
    pytest.importorskip("torch", reason="the torch extra")
    expected = torch_forward(state_dict, golden["image"][None])[0]
    np.testing.assert_allclose(expected, golden["logits"], atol=1e-4 * np.abs(expected).max())
    x = np.random.default_rng(1).uniform(0, 255, (2, 100, 132, 3)).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(classifier(x)),
        torch_forward(state_dict, x),
        atol=2e-3 * max(1.0, float(np.abs(classifier(x)).max())),
        rtol=0,
    )


@pytest.mark.parametrize("shape,kernel,stride", [((2, 9, 12, 5), 3, 1), ((1, 11, 8, 4), 5, 2), ((2, 6, 7, 3), 3, 2)])
def test_depthwise_conv_is_the_grouped_convolution(shape, kernel, stride):
    rng = np.random.default_rng(1)
    x, k = rng.standard_normal(shape), rng.standard_normal((kernel, kernel, 1, shape[-1]))
    got = np.asarray(jax.jit(efficientnet.depthwise_conv, static_argnums=2)(jnp.float32(x), jnp.float32(k), stride))

    def grouped(x, k):
        numbers = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_general_dilated(x, k, (stride,) * 2, "SAME", dimension_numbers=numbers,
                                            feature_group_count=shape[-1])  # fmt: skip

    with jax.enable_x64(True):
        exact, magnitude = np.asarray(grouped(x, k)), np.asarray(grouped(np.abs(x), np.abs(k)))
    assert got.shape == exact.shape == (shape[0], -(-shape[1] // stride), -(-shape[2] // stride), shape[3])
    # float32 inputs (relative error 2^-24 each) and a sum of k^2 rounded products: each output
    # is within (k^2 + 2) 2^-24 of the sum of its terms' magnitudes.
    bound = (kernel**2 + 2) * 2.0**-24 * magnitude
    assert np.all(np.abs(got - exact) <= bound), np.max(np.abs(got - exact) / bound)
    with pytest.raises(ValueError, match="kernel"):
        efficientnet.depthwise_conv(jnp.float32(x), jnp.float32(k[:, :, :, :-1]), stride)


@pytest.mark.parametrize("channels", [3, 16, 17, 40])
def test_pointwise_conv_is_the_one_by_one_convolution_under_jit_and_batches(channels):
    # 16 channels or fewer take the multiply-add path, more the matrix product: both checked.
    rng = np.random.default_rng(channels)
    x, k = rng.standard_normal((2, 5, 7, channels)), rng.standard_normal((1, 1, channels, 6))
    got = np.asarray(jax.jit(efficientnet.pointwise_conv)(jnp.float32(x), jnp.float32(k)))
    exact, magnitude = np.einsum("bhwc,cf->bhwf", x, k[0, 0]), np.einsum("bhwc,cf->bhwf", np.abs(x), np.abs(k[0, 0]))
    # float32 operands and a sum of C rounded products, as in the depthwise bound.
    assert got.shape == (2, 5, 7, 6)
    assert np.all(np.abs(got - exact) <= (channels + 2) * 2.0**-24 * magnitude)
    one = np.asarray(efficientnet.pointwise_conv(jnp.float32(x[1:]), jnp.float32(k)))
    np.testing.assert_allclose(one, got[1:], rtol=0, atol=(channels + 2) * 2.0**-23 * magnitude[1:].max())
    with pytest.raises(ValueError, match=rf"kernel must be \(1, 1, {channels}, F\)"):
        efficientnet.pointwise_conv(jnp.float32(x), jnp.float32(k[:, :, :-1]))
    with pytest.raises(ValueError, match="kernel must be"):
        efficientnet.pointwise_conv(jnp.float32(x), jnp.zeros((3, 3, channels, 6)))


@pytest.mark.parametrize("size,kernel,stride,expected", [(240, 3, 2, (0, 1)), (11, 5, 2, (2, 2)), (9, 3, 1, (1, 1)),
                                                         (7, 1, 2, (0, 0)), (8, 5, 2, (1, 2))])  # fmt: skip
def test_same_padding_is_tensorflows(size, kernel, stride, expected):
    assert efficientnet.same_padding(size, kernel, stride) == expected
    before, after = expected
    assert (size + before + after - kernel) // stride + 1 == -(-size // stride)


def test_valid_depthwise_conv_of_the_padded_input_is_the_same_one():
    rng = np.random.default_rng(4)
    x, k = jnp.float32(rng.standard_normal((2, 11, 8, 4))), jnp.float32(rng.standard_normal((5, 5, 1, 4)))
    pads = [efficientnet.same_padding(size, 5, 2) for size in x.shape[1:3]]
    padded = jnp.pad(x, ((0, 0), *pads, (0, 0)))
    np.testing.assert_array_equal(
        efficientnet.depthwise_conv(padded, k, 2, "VALID"), efficientnet.depthwise_conv(x, k, 2, "SAME")
    )
    with pytest.raises(ValueError, match="padding must be"):
        efficientnet.depthwise_conv(x, k, 2, "same")
    with pytest.raises(ValueError, match="does not fit"):
        efficientnet.depthwise_conv(x[:, :3], k, 1, "VALID")


def test_the_padded_border_is_zero_however_large_the_expansion_bias():
    # The blocks pad their input and zero the border after the expansion; a positive bias would
    # otherwise put relu6(bias) there. Against the same network with the expanded map padded.
    params = efficientnet.pretrained_params("lite0")
    params["params"]["block1_expand"]["bias"] = params["params"]["block1_expand"]["bias"] + 3.0
    net = efficientnet.EfficientNetLite("lite0", outputs=(1,))
    x = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (1, 32, 48, 3)), jnp.float32)
    got = np.asarray(net.apply(params, x)[0])
    p = params["params"]

    def conv(x, name, stride=1, groups=1):
        k = p[name]["kernel"]
        numbers = ("NHWC", "HWIO", "NHWC")
        y = jax.lax.conv_general_dilated(x, k, (stride,) * 2, "SAME", dimension_numbers=numbers,
                                         feature_group_count=groups)  # fmt: skip
        return y + p[name]["bias"]

    y = jax.nn.relu6(conv(x, "stem", 2))
    y = conv(jax.nn.relu6(conv(y, "block0_depthwise", groups=32)), "block0_project")
    y = jax.nn.relu6(conv(y, "block1_expand"))
    y = conv(jax.nn.relu6(conv(y, "block1_depthwise", 2, groups=96)), "block1_project")
    np.testing.assert_allclose(got, np.asarray(y), atol=1e-4 * float(np.abs(y).max()))
