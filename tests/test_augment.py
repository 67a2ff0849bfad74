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


def _donor():
    rgb = np.zeros((20, 30, 3), np.uint8)
    labels = np.zeros((20, 30), np.int32)
    rgb[2:6, 3:8] = (200, 10, 10)  # class 1: a 4 x 5 block
    labels[2:6, 3:8] = 1
    rgb[10:13, 20:22] = (10, 200, 10)  # class 5: a 3 x 2 block, one pixel of it taken by class 1
    labels[10:13, 20:22] = 5
    labels[12, 21], rgb[12, 21] = 1, (200, 10, 10)
    return rgb, labels


def test_paste_instances_pastes_the_source_objects_with_their_labels_unscaled():
    rgb, labels = _frame(1)
    donor_rgb, donor_labels = _donor()
    out, out_labels = augment.paste_instances(rgb, labels, donor_rgb, donor_labels, np.random.default_rng(0), 3, 0.0)
    assert out.dtype == np.uint8 and out_labels.dtype == labels.dtype
    # Both classes pasted (there are two), each object's pixels of its class only, unscaled.
    assert (out_labels == 5).sum() == 5 and np.all(out[out_labels == 5] == (10, 200, 10))
    # class 1: its block and the stray pixel, pasted within one box of the source's (4 x 19), at most
    # covered by class 5 where the two boxes meet
    ones = out_labels == 1
    assert 20 <= ones.sum() <= 21 and np.all(out[ones] == (200, 10, 10))
    # Every pixel that changed, in colour or label, now shows a pasted object.
    changed = np.any(out != rgb, axis=-1) | (out_labels != labels)
    assert np.all((out_labels[changed] == 5) | (out_labels[changed] == 1))
    assert np.array_equal(rgb, _frame(1)[0]), "the input is not changed in place"
    again = augment.paste_instances(rgb, labels, donor_rgb, donor_labels, np.random.default_rng(0), 3, 0.0)
    assert np.array_equal(again[0], out) and np.array_equal(again[1], out_labels)


def test_paste_instances_scales_counts_and_refuses_bad_input():
    rgb, labels = _frame(2)
    donor_rgb, donor_labels = _donor()
    one, one_labels = augment.paste_instances(rgb, labels, donor_rgb, donor_labels, np.random.default_rng(3), 1, 0.0)
    assert len(set(np.unique(one_labels)) - set(np.unique(labels))) == 1  # one object of the two
    none = augment.paste_instances(rgb, labels, donor_rgb, donor_labels, np.random.default_rng(3), 0)
    assert np.array_equal(none[0], rgb) and np.array_equal(none[1], labels)
    empty = augment.paste_instances(rgb, labels, donor_rgb, np.zeros_like(donor_labels), np.random.default_rng(3))
    assert np.array_equal(empty[0], rgb) and np.array_equal(empty[1], labels)
    # Scaled: the 3 x 2 block of class 5 (less the pixel class 1 covers) by 1 / 2 to 2 per side.
    sizes = []
    for seed in range(40):
        _, pasted = augment.paste_instances(rgb, np.zeros_like(labels), donor_rgb, donor_labels,
                                            np.random.default_rng(seed), 2, 1.0)  # fmt: skip
        sizes.append((pasted == 5).sum())
    assert min(sizes) < 5 < max(sizes) and max(sizes) <= 6 * 4
    # A source larger than the frame is cut to it.
    big_rgb, big_labels = np.full((100, 120, 3), 7, np.uint8), np.full((100, 120), 2, np.int32)
    out, out_labels = augment.paste_instances(rgb, labels, big_rgb, big_labels, np.random.default_rng(0), 1, 0.0)
    assert np.all(out_labels == 2) and np.all(out == 7)
    with pytest.raises(ValueError, match="rgb and"):
        augment.paste_instances(rgb, labels[:10], donor_rgb, donor_labels, np.random.default_rng(0))
    with pytest.raises(ValueError, match="source_rgb"):
        augment.paste_instances(rgb, labels, donor_rgb, donor_labels[:5], np.random.default_rng(0))
    with pytest.raises(ValueError, match="count and scale"):
        augment.paste_instances(rgb, labels, donor_rgb, donor_labels, np.random.default_rng(0), -1)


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
