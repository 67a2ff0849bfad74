"""The segmenter's training-frame augmentations (ctxpose_jax.data.augment) and the lmo8_synth_pretrained variants."""

import pathlib

import numpy as np
import pytest

from ctxpose_jax.data import augment

pytest.importorskip("skimage", reason="photograph backgrounds need the photos extra (scikit-image)")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _frame(seed=0, h=48, w=64):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    labels = np.zeros((h, w), np.int32)
    labels[10:30, 20:44] = 3
    return rgb, labels


def test_photometric_is_deterministic_and_keeps_the_frame_format():
    rgb, _ = _frame()
    outs = [augment.photometric(rgb, np.random.default_rng(7)) for _ in range(2)]
    assert outs[0].dtype == np.uint8 and outs[0].shape == rgb.shape
    np.testing.assert_array_equal(outs[0], outs[1])
    changed = [not np.array_equal(augment.photometric(rgb, np.random.default_rng(s)), rgb) for s in range(20)]
    assert sum(changed) >= 15  # seven steps of probability 0.3-0.5: nearly every draw changes the frame


def test_photometric_changes_contrast_and_colour_over_draws():
    rgb, _ = _frame()
    stds = [augment.photometric(rgb, np.random.default_rng(s)).std() for s in range(40)]
    assert min(stds) < 0.8 * rgb.std() and max(stds) > 1.1 * rgb.std()


def test_photometric_refuses_other_formats():
    rgb, _ = _frame()
    with pytest.raises(ValueError, match="uint8"):
        augment.photometric(rgb.astype(np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        augment.photometric(rgb[..., :2], np.random.default_rng(0))


def test_photograph_background_replaces_only_the_background():
    rgb, labels = _frame(h=120, w=160)
    labels = np.zeros((120, 160), np.int32)
    labels[30:90, 40:120] = 2
    out = augment.photograph_background(rgb, labels, np.random.default_rng(3))
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    inner = np.zeros_like(labels, bool)
    inner[36:84, 46:114] = True  # farther from the edge than the feathering reaches
    np.testing.assert_array_equal(out[inner], rgb[inner])
    far = labels == 0
    far[24:96, 34:126] = False
    assert np.mean(np.any(out[far] != rgb[far], axis=-1)) > 0.95
    again = augment.photograph_background(rgb, labels, np.random.default_rng(3))
    np.testing.assert_array_equal(out, again)


def test_photograph_background_of_a_frame_without_objects_is_all_photograph():
    rgb, _ = _frame(h=64, w=96)
    out = augment.photograph_background(rgb, np.zeros((64, 96), np.int32), np.random.default_rng(1))
    assert np.mean(np.any(out != rgb, axis=-1)) > 0.95


def test_photograph_background_refuses_mismatched_labels():
    rgb, labels = _frame()
    with pytest.raises(ValueError, match="labels"):
        augment.photograph_background(rgb, labels[:-1], np.random.default_rng(0))


def _load_config(name):
    from ctxpose_jax.configs import load_config

    return load_config(name)


def test_pretrained_config_variants_set_only_their_levers():
    base = _load_config("lmo8_synth_pretrained")
    both = _load_config("lmo8_synth_pretrained:background,photometric")
    assert (base.segmenter.photograph_background, base.segmenter.photometric) == (0.0, 0.0)
    assert (both.segmenter.photograph_background, both.segmenter.photometric) == (0.8, 0.8)
    assert both.segmenter._replace(photograph_background=0.0, photometric=0.0) == base.segmenter
    assert both.data == base.data
    assert _load_config("lmo8_synth_pretrained:finetune").segmenter.finetune_blocks == 5
    with pytest.raises(ValueError, match="unknown variant 'flip'"):
        _load_config("lmo8_synth_pretrained:flip")
