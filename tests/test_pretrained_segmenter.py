"""The segmenter on the pretrained EfficientNet-Lite0: its parameters, what learns, what a
segmenter directory stores, and a training step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from trees import assert_trees_close

from ctxpose_jax.config import SegmenterTrainConfig
from ctxpose_jax.io import checkpoints
from ctxpose_jax.models import backbones, efficientnet
from ctxpose_jax.models.pretrained_segmenter import PretrainedSegmenter
from ctxpose_jax.segmentation import semantic
from ctxpose_jax.segmentation import training_step as step_lib
from ctxpose_jax.training.train_segmenter import optimiser

CONFIG = semantic.SegmenterConfig(3, scale=1.0, backbone="efficientnet-lite0", decoder_width=32)
SIZE = (64, 96)


@pytest.fixture(scope="module")
def params():
    return semantic.init_params(CONFIG, jax.random.key(0), SIZE)


def test_the_backbone_is_the_package_network_and_logits_have_the_image_size(params):
    assert efficientnet.feature_blocks("lite0") == (2, 4, 10, 15)
    pretrained = efficientnet.pretrained_params("lite0")["params"]
    backbone = params["params"]["backbone"]
    assert set(backbone) == set(pretrained) - {"head", "classifier"}
    assert_trees_close(backbone, {k: pretrained[k] for k in backbone})
    images = jnp.asarray(np.random.default_rng(0).standard_normal((2, *SIZE, 3)), jnp.float32)
    logits = jax.jit(semantic.network(CONFIG).apply)(params, images)
    assert logits.shape == (2, *SIZE, 4)
    with pytest.raises(ValueError, match="multiples of 32"):
        semantic.network(CONFIG).apply(params, images[:, :48])
    with pytest.raises(ValueError, match="width must be a positive multiple of 16"):
        PretrainedSegmenter(4, width=24).init(jax.random.key(0), images)


def test_frozen_and_fine_tuned_parts(params):
    trainable, frozen = step_lib.split_trainable(params, 0)
    assert "backbone" not in trainable["params"] and set(frozen["params"]) == {"backbone"}
    assert_trees_close(step_lib.merge_params(trainable, frozen), params)
    trainable, frozen = step_lib.split_trainable(params, 2, CONFIG.backbone)
    learning = [f"block{b}_{layer}" for b in (14, 15) for layer in ("depthwise", "expand", "project")]
    assert sorted(trainable["params"]["backbone"]) == learning
    assert "block13_project" in frozen["params"]["backbone"]
    with pytest.raises(ValueError, match="backbone must be one of"):
        step_lib.split_trainable(params, 2)  # which blocks are last is the backbone's to say


def test_every_registered_backbone_is_complete():
    for name, spec in backbones.BACKBONES.items():
        assert set(spec) and spec.weights and callable(spec.network) and callable(spec.prepare), name
    spec = backbones.backbone("efficientnet-lite0")
    pretrained = spec.pretrained()
    # the network's parameters are exactly what the package provides for it, in block order
    shapes = jax.eval_shape(lambda: spec.network(name="backbone").init(jax.random.key(0), jnp.zeros((1, 64, 64, 3))))
    assert jax.tree.map(lambda x: x.shape, shapes["params"]) == jax.tree.map(np.shape, pretrained)
    assert [spec.block_of(k) for k in ("stem", "block0_depthwise", "block15_project")] == [-1, 0, 15]
    # ImageNet-normalised RGB back to EfficientNet's (x - 127) / 128 of 0..255
    rgb = np.array([[[[0, 127, 255]]]], np.uint8)
    from ctxpose_jax.data.input_pipeline import normalise_image

    np.testing.assert_allclose(spec.prepare(jnp.asarray(normalise_image(rgb))), (rgb - 127.0) / 128.0, atol=1e-5)
    with pytest.raises(ValueError, match=r"backbone must be one of \['efficientnet-lite0'"):
        backbones.backbone("resnet-18")


def test_a_directory_stores_only_what_training_changed(params, tmp_path):
    checkpoints.save_segmenter(tmp_path / "frozen", CONFIG, params)
    stored = checkpoints.ocp.StandardCheckpointer().restore(tmp_path / "frozen" / "params")
    assert "backbone" not in stored["params"]
    config, loaded, _ = checkpoints.load_segmenter(tmp_path / "frozen")
    assert config == CONFIG
    assert_trees_close(loaded, params)
    tuned = jax.tree.map(np.asarray, params)
    tuned["params"]["backbone"]["block15_project"] = {
        k: v + 0.5 for k, v in tuned["params"]["backbone"]["block15_project"].items()
    }
    checkpoints.save_segmenter(tmp_path / "tuned", CONFIG, tuned)
    stored = checkpoints.ocp.StandardCheckpointer().restore(tmp_path / "tuned" / "params")
    assert list(stored["params"]["backbone"]) == ["block15_project"]
    assert_trees_close(checkpoints.load_segmenter(tmp_path / "tuned")[1], tuned)


@pytest.mark.slow
@pytest.mark.parametrize("finetune_blocks", [0, 1])
def test_training_steps_lower_the_loss_and_leave_frozen_layers(params, finetune_blocks):
    seg = SegmenterTrainConfig(steps=20, learning_rate=3e-3, finetune_blocks=finetune_blocks,
                               network=semantic.SegmenterConfig(0, backbone="efficientnet-lite0"))  # fmt: skip
    trainable, frozen = step_lib.split_trainable(params, finetune_blocks, CONFIG.backbone)
    state = step_lib.init_state(trainable, optimiser(seg))
    rng = np.random.default_rng(1)
    images = jnp.asarray(rng.standard_normal((2, *SIZE, 3)), jnp.float32)
    labels = jnp.asarray((images[..., 0] > 0.5).astype(np.int32) * 2)
    # Not donated: the state's arrays are the module fixture's, which the other tests read.
    step = jax.jit(functools.partial(step_lib.train_step, net=semantic.network(CONFIG), class_weights=jnp.ones(4)))
    losses = []
    for _ in range(8):
        state, loss = step(state, images, labels, frozen)
        losses.append(float(loss))
    assert losses[-1] < 0.8 * losses[0], losses
    assert int(state.step) == 8
    after = step_lib.merge_params(state.params, frozen)
    assert_trees_close(after["params"]["backbone"]["block14_project"], params["params"]["backbone"]["block14_project"])
    changed = not np.allclose(after["params"]["backbone"]["block15_project"]["kernel"],
                              params["params"]["backbone"]["block15_project"]["kernel"])  # fmt: skip
    assert changed == (finetune_blocks == 1)
