"""Segmentation stage: labels, masks and boxes, loss, IoU, the network's shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax.data import input_pipeline
from ctxpose_jax.models.segmenter import Segmenter, space_to_depth
from ctxpose_jax.segmentation import semantic


def test_label_image_and_regions_use_the_largest_component_for_the_box():
    mask_a = np.zeros((40, 60), bool)
    mask_a[5:15, 5:25] = True  # large blob
    mask_a[30:33, 50:53] = True  # small stray blob of the same class
    mask_b = np.zeros((40, 60), bool)
    mask_b[20:30, 30:40] = True
    labels = input_pipeline.label_image((40, 60), [(0, mask_a), (2, mask_b)])
    assert labels.dtype == np.int32 and set(np.unique(labels)) == {0, 1, 3}
    regions = semantic.masks_from_labels(labels, num_objects=3)
    assert set(regions) == {0, 2}
    assert regions[0].bbox == (5, 5, 20, 10)  # the stray blob is left out of the box ...
    assert regions[0].mask[31, 51] and regions[0].pixels == 200 + 9  # ... but stays in the mask
    assert regions[2].bbox == (30, 20, 10, 10)
    assert set(semantic.masks_from_labels(labels, 3, min_pixels=150)) == {0}


def test_confusion_and_iou():
    truth = np.array([[0, 0, 1, 1], [0, 2, 2, 1]])
    pred = np.array([[0, 1, 1, 1], [0, 2, 0, 1]])
    confusion = semantic.confusion_matrix(pred, truth, 4)
    assert confusion.sum() == 8 and confusion[0, 0] == 2 and confusion[0, 1] == 1 and confusion[2, 0] == 1
    iou = semantic.intersection_over_union(confusion)
    np.testing.assert_allclose(iou[:3], [2 / 4, 3 / 4, 1 / 2])
    assert np.isnan(iou[3])  # absent from both
    with pytest.raises(ValueError, match="differ in shape"):
        semantic.confusion_matrix(pred[:1], truth, 4)


def test_loss_jit_batched_and_shapes():
    logits = jnp.zeros((2, 8, 8, 3))
    labels = jnp.ones((2, 8, 8), jnp.int32)
    np.testing.assert_allclose(jax.jit(semantic.segmentation_loss)(logits, labels), np.log(3), rtol=1e-6)
    confident = jnp.zeros((2, 8, 8, 3)).at[..., 1].set(20.0)
    assert float(semantic.segmentation_loss(confident, labels)) < 1e-6
    grads = jax.grad(semantic.segmentation_loss)(logits, labels)
    assert np.all(np.isfinite(grads)) and float(grads[..., 1].sum()) < 0
    with pytest.raises(ValueError, match="do not match"):
        semantic.segmentation_loss(logits, labels[:, :4])


def test_loss_and_its_gradient_are_the_weighted_cross_entropy():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (2, 5, 7, 4))
    labels = rng.integers(0, 4, (2, 5, 7))
    weights = np.array([1.0, 5.0, 2.0, 0.5])
    # float64 by hand: log-softmax, the label's term, weighted mean; its gradient (softmax - one-hot) w / sum w.
    log_p = logits - logits.max(-1, keepdims=True)
    log_p -= np.log(np.exp(log_p).sum(-1, keepdims=True))
    w = weights[labels]
    nll = -np.take_along_axis(log_p, labels[..., None], -1)[..., 0]
    expected = (w * nll).sum() / w.sum()
    one_hot = np.eye(4)[labels]
    expected_grad = (np.exp(log_p) - one_hot) * (w / w.sum())[..., None]
    class_weights = jnp.asarray(weights, jnp.float32)
    loss_fn = jax.jit(lambda x: semantic.segmentation_loss(x, jnp.asarray(labels), class_weights=class_weights))
    loss, grad = jax.value_and_grad(loss_fn)(jnp.asarray(logits, jnp.float32))
    # float32 log-softmax of logits up to about 10: a few ulp of the terms, relative 1e-5 of the mean.
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), expected_grad, rtol=0, atol=1e-6)


def test_segmenter_shapes_and_network_size():
    net = Segmenter(num_classes=4, widths=(4, 8, 8, 8))
    image = jnp.zeros((2, 32, 48, 3))
    params = net.init(jax.random.PRNGKey(0), image)
    assert jax.jit(net.apply)(params, image).shape == (2, 32, 48, 4)
    with pytest.raises(ValueError, match="multiples of 16"):
        net.apply(params, jnp.zeros((1, 30, 48, 3)))
    assert semantic.network_size(480, 640, 0.4) == (192, 256)
    assert semantic.network_size(480, 640, 0.25) == (128, 160)
    config = semantic.SegmenterConfig(3, 0.5, (4, 8, 8, 8))
    labels, confidence = jax.jit(semantic.segment, static_argnums=(2, 3))(params, image, config, (64, 96))
    assert labels.shape == confidence.shape == (2, 64, 96) and labels.dtype == jnp.int32
    assert int(labels.max()) <= 3 and confidence.dtype == jnp.float32
    assert float(confidence.min()) >= 1 / 4 - 1e-6 and float(confidence.max()) <= 1.0


def test_one_region_per_object_keeps_the_most_confident_region():
    labels = np.zeros((20, 30), np.int32)
    labels[2:8, 2:10] = 1  # 48 pixels
    labels[12:15, 20:23] = 1  # 9 pixels of the same class, elsewhere
    labels[10, 0] = labels[11, 1] = 2  # diagonal neighbours: one 8-connected region
    labels[18, 28] = 7  # not an object class of num_objects=3: kept
    kept = semantic.one_region_per_object(labels, 3)
    expected = labels.copy()
    expected[12:15, 20:23] = 0
    np.testing.assert_array_equal(kept, expected)
    confidence = np.full(labels.shape, 0.1, np.float32)
    confidence[12:15, 20:23] = 0.9  # 8.1 against 4.8: the small, sure region wins
    kept = semantic.one_region_per_object(labels, 3, confidence)
    assert np.count_nonzero(kept == 1) == 9 and kept[13, 21] == 1 and kept[3, 3] == 0
    np.testing.assert_array_equal(kept == 2, labels == 2)
    np.testing.assert_array_equal(semantic.one_region_per_object(np.zeros((4, 4), np.int32), 3), 0)
    with pytest.raises(ValueError, match=r"labels must be \(H, W\)"):
        semantic.one_region_per_object(labels[None], 3)
    with pytest.raises(ValueError, match="confidence"):
        semantic.one_region_per_object(labels, 3, confidence[:5])


def test_fifth_stage_halves_the_deepest_resolution_and_needs_multiples_of_32():
    net = Segmenter(num_classes=3, widths=(4, 4, 8, 8, 8), norm="group")
    assert net.size_multiple == 32 and Segmenter(3, (4, 4, 4), stem=2).size_multiple == 16
    images = jax.random.normal(jax.random.PRNGKey(1), (2, 32, 64, 3))
    params = net.init(jax.random.PRNGKey(0), images[:1])
    stages = {k for k in params["params"] if k.startswith("_DoubleConv_")}
    assert len(stages) == 2 * 5 + 1  # encoder, decoder and the bottleneck between them
    assert params["params"]["_DoubleConv_5"]["Conv_0"]["kernel"].shape == (3, 3, 8, 8)  # the 1/32 bottleneck
    logits = jax.jit(net.apply)(params, images)
    assert logits.shape == (2, 32, 64, 3) and np.all(np.isfinite(logits))
    with pytest.raises(ValueError, match="multiples of 32"):
        net.apply(params, jnp.zeros((1, 48, 64, 3)))
    with pytest.raises(ValueError, match="at least one encoder stage"):
        Segmenter(num_classes=3, widths=()).init(jax.random.PRNGKey(0), images[:1])
    assert semantic.network_size(480, 640, 0.4, net.size_multiple) == (192, 256)


def test_group_normalised_segmenter_is_per_image_and_checks_its_widths():
    net = Segmenter(num_classes=3, widths=(4, 8, 8, 8), norm="group")
    images = jax.random.normal(jax.random.PRNGKey(1), (3, 32, 32, 3))
    params = net.init(jax.random.PRNGKey(0), images[:1])
    norms = [k for k in jax.tree_util.tree_leaves_with_path(params) if "GroupNorm" in jax.tree_util.keystr(k[0])]
    assert len(norms) == 2 * 2 * 9  # scale and bias after each of the 18 3x3 convolutions
    batched = jax.jit(net.apply)(params, images)
    alone = jnp.concatenate([net.apply(params, images[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(batched, alone, atol=1e-5)  # statistics per image, not per batch
    scaled = net.apply(params, 3.0 * images)  # normalised after the first convolution: contrast-invariant
    np.testing.assert_allclose(scaled, batched, atol=1e-3)
    plain = Segmenter(num_classes=3, widths=(4, 8, 8, 8)).init(jax.random.PRNGKey(0), images[:1])
    assert not any("GroupNorm" in jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(plain))
    with pytest.raises(ValueError, match="multiples of 4"):
        Segmenter(num_classes=3, widths=(6, 8, 8, 8), norm="group").init(jax.random.PRNGKey(0), images[:1])
    with pytest.raises(ValueError, match="norm must be one of"):
        Segmenter(num_classes=3, widths=(4, 8, 8, 8), norm="batch").init(jax.random.PRNGKey(0), images[:1])


def test_segmenter_directory_keeps_the_normalisation(tmp_path):
    from ctxpose_jax.io import checkpoints

    config = semantic.SegmenterConfig(num_objects=2, scale=0.5, widths=(4, 4, 4, 4), norm="group")
    params = Segmenter(3, config.widths, config.norm).init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 48, 3)))
    checkpoints.export_segmenter(tmp_path / "seg", config, params)
    loaded, loaded_params, _ = checkpoints.load_segmenter(tmp_path / "seg")
    assert loaded == config
    rgb = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    np.testing.assert_array_equal(semantic.labeller(loaded_params, loaded)(rgb), semantic.labeller(params, config)(rgb))


def test_space_to_depth_folds_each_block_into_channels():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 8, 3))
    folded = jax.jit(space_to_depth, static_argnums=1)(x, 2)
    assert folded.shape == (2, 3, 4, 12)
    for a in range(2):
        for b in range(2):
            np.testing.assert_array_equal(folded[..., (2 * a + b) * 3 : (2 * a + b + 1) * 3], x[:, a::2, b::2])
    np.testing.assert_array_equal(space_to_depth(x, 1), x)
    with pytest.raises(ValueError, match="not divisible by 4"):
        space_to_depth(x, 4)


def test_half_resolution_stem_keeps_the_output_size_and_checks_it(tmp_path):
    from ctxpose_jax.io import checkpoints

    config = semantic.SegmenterConfig(num_objects=2, scale=0.5, widths=(4, 4, 4, 4), norm="group", stem=2)
    net = semantic.network(config)
    assert net.size_multiple == 32
    images = jax.random.normal(jax.random.PRNGKey(1), (2, 32, 64, 3))
    params = jax.jit(net.init)(jax.random.PRNGKey(0), images[:1])
    first = params["params"]["_DoubleConv_0"]["Conv_0"]["kernel"]
    assert first.shape == (3, 3, 12, 4)  # the first convolution sees the 2 x 2 blocks' 12 channels
    logits = jax.jit(net.apply)(params, images)
    assert logits.shape == (2, 32, 64, 3) and np.all(np.isfinite(logits))
    with pytest.raises(ValueError, match="multiples of 32"):
        net.apply(params, jnp.zeros((1, 48, 64, 3)))
    with pytest.raises(ValueError, match="stem must be one of"):
        Segmenter(num_classes=3, widths=(4, 4, 4, 4), stem=3).init(jax.random.PRNGKey(0), images[:1])
    assert semantic.network_size(480, 640, 0.4, 32) == (192, 256)
    assert semantic.network_size(480, 640, 0.35, 32) == (160, 224)
    checkpoints.export_segmenter(tmp_path / "seg", config, params)
    loaded, loaded_params, _ = checkpoints.load_segmenter(tmp_path / "seg")
    assert loaded == config
    rgb = np.random.default_rng(0).integers(0, 255, (64, 80, 3), dtype=np.uint8)  # network image 32 x 32
    labels = semantic.labeller(loaded_params, loaded)(rgb)
    assert labels.shape == (64, 80) and labels.max() <= 2
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training.train_segmenter import train_and_evaluate_segmenter

    train_config = config_lib.TrainConfig()
    stem = lambda k, **fields: train_config.segmenter._replace(network=semantic.SegmenterConfig(0, stem=k), **fields)
    for segmenter in (stem(3), stem(2, crop=(48, 64))):
        with pytest.raises(ValueError, match="segmenter.network.stem must be one of|positive multiples of 32"):
            train_and_evaluate_segmenter(train_config._replace(segmenter=segmenter), tmp_path / "work")
    assert not (tmp_path / "work" / "segmenter_config.json").exists()  # refused before any data is rendered


def test_random_zoom_moves_colours_and_labels_together():
    from ctxpose_jax.training.train_segmenter import random_zoom

    labels = np.zeros((60, 80), np.int32)
    labels[10:30, 20:50], labels[35:55, 5:25] = 1, 7
    palette = np.array([[0, 0, 0]] + [[30 * k, 255 - 30 * k, 100] for k in range(1, 8)], np.uint8)
    rgb = palette[labels]
    same = random_zoom(rgb, labels, np.random.default_rng(0), 0.0)
    assert same[0] is rgb and same[1] is labels
    areas = []
    for seed in range(20):
        zoomed_rgb, zoomed = random_zoom(rgb, labels, np.random.default_rng(seed), 0.5)
        assert zoomed.shape == labels.shape and zoomed.dtype == np.int32 and set(np.unique(zoomed)) <= {0, 1, 7}
        # away from class edges (where the colour is interpolated) each pixel shows its label's colour
        inner = np.ones_like(labels, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                inner &= np.roll(zoomed, (dy, dx), (0, 1)) == zoomed
        inner[[0, -1]], inner[:, [0, -1]] = False, False
        np.testing.assert_allclose(zoomed_rgb[inner], palette[zoomed[inner]], atol=2)
        areas.append((zoomed > 0).mean())
        again = random_zoom(rgb, labels, np.random.default_rng(seed), 0.5)
        np.testing.assert_array_equal(again[1], zoomed)
    assert np.std(areas) > 0.02  # the object pixels' share changes with the zoom
    with pytest.raises(ValueError, match="differ in size"):
        random_zoom(rgb, labels[:50], np.random.default_rng(0), 0.5)


def test_object_weight_shifts_the_loss_towards_object_pixels():
    labels = jnp.zeros((1, 4, 4), jnp.int32).at[0, 0, 0].set(1)
    wrong_on_object = jnp.zeros((1, 4, 4, 2)).at[..., 0].set(5.0)  # says background everywhere
    plain = float(semantic.segmentation_loss(wrong_on_object, labels))
    weighted = float(semantic.segmentation_loss(wrong_on_object, labels, object_weight=5.0))
    wrong, right = np.log1p(np.exp(5.0)), np.log1p(np.exp(-5.0))  # object pixel, background pixels
    np.testing.assert_allclose(plain, (wrong + 15 * right) / 16, rtol=1e-5)
    np.testing.assert_allclose(weighted, (5 * wrong + 15 * right) / 20, rtol=1e-5)


def test_labeller_labels_full_size_images_and_rejects_wrong_ones():
    config = semantic.SegmenterConfig(num_objects=2, scale=0.5, widths=(4, 4, 4, 4))
    net = Segmenter(3, config.widths)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 48, 3)))
    label = semantic.labeller(params, config)
    rgb = np.random.default_rng(0).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    labels = label(rgb)
    assert labels.shape == (64, 96) and labels.dtype == np.int32 and set(np.unique(labels)) <= {0, 1, 2}
    size = semantic.network_size(64, 96, 0.5)
    direct, confidence = semantic.segment(params, semantic.prepare_image(rgb, size)[None], config, (64, 96))
    np.testing.assert_array_equal(semantic.labeller(params, config, one_region=False)(rgb), np.asarray(direct[0]))
    one = semantic.one_region_per_object(np.asarray(direct[0]), 2, np.asarray(confidence[0]))
    np.testing.assert_array_equal(labels, one)
    for bad in (rgb[..., 0], rgb.astype(np.float32), rgb[..., :2]):
        with pytest.raises(ValueError, match="rgb must be"):
            label(bad)


def test_labeller_min_confidence_makes_unsure_pixels_background():
    config = semantic.SegmenterConfig(num_objects=2, scale=0.5, widths=(4, 4, 4, 4))
    params = Segmenter(3, config.widths).init(jax.random.PRNGKey(1), jnp.zeros((1, 32, 48, 3)))
    rgb = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    size = semantic.network_size(64, 96, 0.5)
    direct, confidence = semantic.segment(params, semantic.prepare_image(rgb, size)[None], config, (64, 96))
    direct, confidence = np.asarray(direct[0]), np.asarray(confidence[0])
    threshold = float(np.median(confidence))  # half the pixels fall below it
    kept = semantic.labeller(params, config, one_region=False, min_confidence=threshold)(rgb)
    np.testing.assert_array_equal(kept, np.where(confidence < threshold, 0, direct))
    assert np.any((kept == 0) & (direct != 0))
    one = semantic.labeller(params, config, min_confidence=threshold)(rgb)
    np.testing.assert_array_equal(one, semantic.one_region_per_object(kept, 2, confidence))
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="min_confidence"):
            semantic.labeller(params, config, min_confidence=bad)


def test_ensemble_labeller_averages_its_members_probabilities():
    small = semantic.SegmenterConfig(num_objects=2, scale=0.5, widths=(4, 4, 4, 4))
    large = semantic.SegmenterConfig(num_objects=2, scale=0.25, widths=(4, 8, 8, 8), norm="group")
    rgb = np.random.default_rng(2).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    members, mean = [], 0.0
    for seed, config in enumerate((small, large)):
        size = semantic.network_size(64, 96, config.scale)
        params = semantic.network(config).init(jax.random.PRNGKey(seed), jnp.zeros((1, *size, 3)))
        members.append((params, config))
        mean = (
            mean
            + np.asarray(semantic.probabilities(params, semantic.prepare_image(rgb, size)[None], config, (64, 96)))[0]
        )
    mean = mean / 2
    np.testing.assert_allclose(mean.sum(-1), 1.0, rtol=1e-5)
    labels = semantic.ensemble_labeller(members, one_region=False)(rgb)
    np.testing.assert_array_equal(labels, np.argmax(mean, -1))
    one = semantic.ensemble_labeller(members)(rgb)
    np.testing.assert_array_equal(one, semantic.one_region_per_object(np.argmax(mean, -1), 2, mean.max(-1)))
    size = semantic.network_size(64, 96, small.scale)
    direct = semantic.segment(members[0][0], semantic.prepare_image(rgb, size)[None], small, (64, 96))
    alone = semantic.ensemble_outputs(members[:1])(rgb)
    np.testing.assert_array_equal(alone[0], np.asarray(direct[0][0]))
    np.testing.assert_allclose(alone[1], np.asarray(direct[1][0]), rtol=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        semantic.ensemble_labeller([])
    with pytest.raises(ValueError, match="different numbers of objects"):
        semantic.ensemble_labeller([members[0], (members[1][0], large._replace(num_objects=3))])
    with pytest.raises(ValueError, match="rgb must be"):
        semantic.ensemble_labeller(members)(rgb[..., 0])


def test_segmentation_pictures_and_their_shape_checks():
    from ctxpose_jax.utils import visualization

    rgb = np.full((40, 60, 3), 128, np.uint8)
    truth = np.zeros((40, 60), np.int32)
    truth[10:20, 10:30] = 1
    predicted = np.roll(truth, 5, axis=1)
    panel = visualization.segmentation_panel(rgb, truth, predicted, ["background", "5"])
    assert panel.dtype == np.uint8 and panel.shape[1] == 180 and panel.shape[0] > 40
    errors = panel[:40, 120:]
    assert np.any(errors[15, 12] != 128) and np.all(errors[35, 50] == 128)  # a missed pixel tinted, background not
    with pytest.raises(ValueError, match="differ"):
        visualization.segmentation_panel(rgb, truth, predicted[:30], ["background", "5"])
    confusion = semantic.confusion_matrix(predicted, truth, 2)
    picture = visualization.confusion_picture(confusion, ["background", "5"])
    assert picture.dtype == np.uint8 and picture.ndim == 3
    with pytest.raises(ValueError, match="square"):
        visualization.confusion_picture(confusion[:1], ["background", "5"])


def test_class_weights_balance_the_objects_and_replace_the_object_weight():
    weights = semantic.balanced_class_weights(np.array([1000, 30, 10, 0, 60]), object_weight=5.0)
    assert weights.dtype == np.float32 and weights[0] == 1.0 and weights[3] == 5.0  # absent: object_weight
    np.testing.assert_allclose(weights[[1, 2, 4]] * [30, 10, 60], [5.0 * 100 / 3] * 3, rtol=1e-6)  # equal totals
    np.testing.assert_allclose(semantic.balanced_class_weights(np.array([9, 4, 4]), 2.0), [1, 2, 2])
    with pytest.raises(ValueError, match="non-negative counts"):
        semantic.balanced_class_weights(np.array([5, -1]))
    logits = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 4, 3))
    labels = jax.random.randint(jax.random.PRNGKey(1), (2, 4, 4), 0, 3)
    as_objects = jnp.array([1.0, 5.0, 5.0])
    np.testing.assert_allclose(
        jax.jit(semantic.segmentation_loss)(logits, labels, class_weights=as_objects),
        semantic.segmentation_loss(logits, labels, object_weight=5.0),
        rtol=1e-6,
    )
    only_class_2 = float(semantic.segmentation_loss(logits, labels, class_weights=jnp.array([0.0, 0.0, 1.0])))
    nll = -jax.nn.log_softmax(logits)[..., 2]
    np.testing.assert_allclose(only_class_2, float(nll[labels == 2].mean()), rtol=1e-5)
    with pytest.raises(ValueError, match="class_weights"):
        semantic.segmentation_loss(logits, labels, class_weights=jnp.ones(4))


def test_random_crop_cuts_colours_and_labels_together(tmp_path):
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training.train_segmenter import random_crop, train_and_evaluate_segmenter

    labels = np.arange(60 * 80, dtype=np.int32).reshape(60, 80)
    image = np.stack([labels, -labels], -1).astype(np.float32)
    corners = set()
    for seed in range(300):
        crop_image, crop_labels = random_crop(image, labels, np.random.default_rng(seed), (32, 48))
        assert crop_image.shape == (32, 48, 2) and crop_labels.shape == (32, 48)
        np.testing.assert_array_equal(crop_image[..., 0], crop_labels)
        y, x = divmod(int(crop_labels[0, 0]), 80)
        assert 0 <= y <= 28 and 0 <= x <= 32
        np.testing.assert_array_equal(crop_labels, labels[y : y + 32, x : x + 48])
        corners.add((y in (0, 28), x in (0, 32)))
    assert (True, True) in corners and (False, False) in corners  # the edges are reachable, the middle too
    with pytest.raises(ValueError, match="larger than the image"):
        random_crop(image, labels, np.random.default_rng(0), (64, 48))
    with pytest.raises(ValueError, match="differ in size"):
        random_crop(image, labels[:50], np.random.default_rng(0), (32, 48))
    config = config_lib.TrainConfig()
    bad = config._replace(segmenter=config.segmenter._replace(crop=(30, 64)))
    with pytest.raises(ValueError, match=r"segmenter.crop must be \(\) or \(h, w\)"):
        train_and_evaluate_segmenter(bad, tmp_path)  # refused before any data is rendered
    assert not (tmp_path / "segmenter_config.json").exists()


def _one_frame_dataset(seed: int):
    """A training split of one random 48 x 64 frame, as ``train_segmenter._batch`` reads
    one: ``(dataset, rgb, labels)``."""
    import types

    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
    labels = (rng.uniform(size=(48, 64)) < 0.3).astype(np.int32)

    class OneFrame:
        def frame_labels(self, group):
            return types.SimpleNamespace(rgb=rgb), [], labels

    return OneFrame(), rgb, labels


def test_segmenter_colour_jitter_reaches_the_training_frames_and_is_checked(tmp_path):
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training.train_segmenter import _batch, train_and_evaluate_segmenter

    one_frame, rgb, labels = _one_frame_dataset(0)

    def images(jitter):
        config = config_lib.TrainConfig()
        config = config._replace(segmenter=config.segmenter._replace(batch_size=2, colour_jitter=jitter))
        return _batch((one_frame, [[0]]), [], config, (48, 64), step=3)

    still, still_labels = images((0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(still[0], semantic.prepare_image(rgb, (48, 64)), atol=0.05)
    mild, mild_labels = images((0.2, 0.2, 0.2, 0.05))
    strong, _ = images((0.6, 0.6, 0.9, 0.05))
    np.testing.assert_array_equal(mild_labels, still_labels)  # the labels never move
    assert 0 < np.abs(mild - still).mean() < np.abs(strong - still).mean()
    config = config_lib.TrainConfig()
    for jitter in [(0.2, 0.2, 0.2), (0.2, 1.0, 0.2, 0.05), (0.2, 0.2, 0.2, 0.6), (-0.1, 0.2, 0.2, 0.05)]:
        bad = config._replace(segmenter=config.segmenter._replace(colour_jitter=jitter))
        with pytest.raises(ValueError, match=r"segmenter.colour_jitter must be"):
            train_and_evaluate_segmenter(bad, tmp_path)  # refused before any data is rendered
    assert not (tmp_path / "segmenter_config.json").exists()


def test_segmenter_greyscale_frames_keep_their_labels_and_are_checked(tmp_path):
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.data.input_pipeline import IMAGENET_MEAN, IMAGENET_STD
    from ctxpose_jax.training.train_segmenter import _batch, train_and_evaluate_segmenter

    one_frame, _, _ = _one_frame_dataset(1)

    def images(greyscale, step=3, augment=True):
        config = config_lib.TrainConfig()
        config = config._replace(
            segmenter=config.segmenter._replace(batch_size=6, greyscale=greyscale),
            pipeline=config.pipeline._replace(augment=augment),
        )
        return _batch((one_frame, [[0]]), [], config, (48, 64), step=step)

    is_grey = lambda image: np.ptp(image * IMAGENET_STD + IMAGENET_MEAN, axis=-1).max() < 1e-5
    colour, colour_labels = images(0.0)
    assert not any(is_grey(image) for image in colour)
    grey, grey_labels = images(1.0)
    assert all(is_grey(image) for image in grey)
    np.testing.assert_array_equal(grey_labels, colour_labels)  # the labels never move
    half = [is_grey(image) for step in range(8) for image in images(0.5, step)[0]]
    assert 0 < sum(half) < len(half)
    assert not any(is_grey(image) for image in images(1.0, augment=False)[0])  # augmentation off: as rendered
    config = config_lib.TrainConfig()
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match=r"segmenter.greyscale must be a probability"):
            train_and_evaluate_segmenter(config._replace(segmenter=config.segmenter._replace(greyscale=bad)), tmp_path)
    assert not (tmp_path / "segmenter_config.json").exists()


@pytest.mark.parametrize("lever", ["photograph_background", "photometric"])
def test_segmenter_background_and_photometric_levers_keep_labels_and_are_checked(tmp_path, lever):
    pytest.importorskip("skimage", reason="photograph backgrounds need the photos extra")
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training.train_segmenter import _batch, train_and_evaluate_segmenter

    one_frame, _, _ = _one_frame_dataset(1)

    def batch(probability, step=2):
        config = config_lib.TrainConfig()
        config = config._replace(segmenter=config.segmenter._replace(batch_size=4, **{lever: probability}))
        return _batch((one_frame, [[0]]), [], config, (48, 64), step=step)

    plain, plain_labels = batch(0.0)
    changed, changed_labels = batch(1.0)
    np.testing.assert_array_equal(changed_labels, plain_labels)  # appearance only: the labels never move
    assert all(np.abs(a - b).mean() > 1e-3 for a, b in zip(changed, plain, strict=True))
    np.testing.assert_array_equal(batch(1.0)[0], changed)  # deterministic for a step
    config = config_lib.TrainConfig()
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match=rf"segmenter.{lever} must be a probability"):
            train_and_evaluate_segmenter(config._replace(segmenter=config.segmenter._replace(**{lever: bad})), tmp_path)
    assert not (tmp_path / "segmenter_config.json").exists()


def test_learning_rate_warm_up_rises_linearly_then_decays_and_is_checked(tmp_path):
    import optax

    from ctxpose_jax import config as config_lib
    from ctxpose_jax.segmentation.training_step import learning_rate_schedule
    from ctxpose_jax.training.train_segmenter import train_and_evaluate_segmenter

    without = learning_rate_schedule(2e-3, 1000)
    cosine = optax.cosine_decay_schedule(2e-3, 1000)
    for step in (0, 1, 100, 500, 999, 1000):
        np.testing.assert_allclose(float(without(step)), float(cosine(step)), rtol=1e-6)  # the schedule of before
    warm = jax.jit(learning_rate_schedule(2e-3, 1000, 100))
    rates = np.array([float(warm(step)) for step in (0, 25, 50, 100, 550, 1000)])
    np.testing.assert_allclose(rates, [0.0, 5e-4, 1e-3, 2e-3, 1e-3, 0.0], rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match=r"warmup_steps must be in \[0, steps=1000\), got 1000"):
        learning_rate_schedule(2e-3, 1000, 1000)
    config = config_lib.TrainConfig()
    for warmup in (-1, config.segmenter.steps):
        bad = config._replace(segmenter=config.segmenter._replace(warmup_steps=warmup))
        with pytest.raises(ValueError, match=r"segmenter.warmup_steps must be in \[0, segmenter.steps="):
            train_and_evaluate_segmenter(bad, tmp_path)  # refused before any data is rendered
    assert not (tmp_path / "segmenter_config.json").exists()


@pytest.mark.parametrize("out_size", [(28, 36), (17, 23), (7, 9), (4, 5), (10, 5)])
def test_resize_logits_is_jax_image_resize_under_jit_and_batches(out_size):
    # Upsampling (x4, x2.5-ish, identity) gathers two neighbours per axis; downsampling, or
    # one axis each way, is jax.image.resize itself.
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 7, 9, 3)) * 10, jnp.float32)
    got = jax.jit(semantic.resize_logits, static_argnums=1)(x, out_size)
    expected = jax.image.resize(x, (2, *out_size, 3), "bilinear")
    assert got.shape == (2, *out_size, 3)
    # Two weights per axis summing to one: each output within a few roundings of max |x|.
    np.testing.assert_allclose(got, expected, rtol=0, atol=8 * 2.0**-24 * float(jnp.abs(x).max()))
    np.testing.assert_allclose(semantic.resize_logits(x[1:], out_size), got[1:], rtol=0,
                               atol=8 * 2.0**-24 * float(jnp.abs(x).max()))  # fmt: skip


def test_segmenter_train_step_under_jit_and_its_checkpoint_tree():
    import functools

    import optax

    from ctxpose_jax.segmentation import training_step as step_lib

    config = semantic.SegmenterConfig(2, scale=1.0, widths=(4, 8))
    net = semantic.network(config)
    params = semantic.init_params(config, jax.random.key(0), (16, 24))
    trainable, frozen = step_lib.split_trainable(params, 0)
    assert frozen == {} and trainable == params  # nothing is frozen without a pretrained backbone
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.standard_normal((2, 16, 24, 3)), jnp.float32)
    labels = jnp.asarray(rng.integers(0, 3, (2, 16, 24)), jnp.int32)
    weights = jnp.array([1.0, 3.0, 2.0])
    schedule = step_lib.learning_rate_schedule(1e-2, 10)
    state = step_lib.init_state(trainable, step_lib.make_optimiser(schedule))
    expected_loss = semantic.segmentation_loss(net.apply(params, images), labels, class_weights=weights)
    step = jax.jit(functools.partial(step_lib.train_step, net=net, class_weights=weights))
    after, loss = step(state, images, labels, frozen)
    np.testing.assert_allclose(float(loss), float(expected_loss), rtol=1e-6)
    assert int(after.step) == 1 and after.tx is state.tx
    # Adam's first step moves each parameter by lr g / (|g| + 1e-8): the step size against the gradient's
    # sign wherever the gradient is well above Adam's epsilon.
    grads = jax.grad(lambda p: semantic.segmentation_loss(net.apply(p, images), labels, class_weights=weights))(params)
    for a, b, g in zip(*(jax.tree.leaves(t) for t in (after.params, params, grads)), strict=True):
        clear = np.abs(np.asarray(g)) > 1e-6
        assert clear.mean() > 0.5
        np.testing.assert_allclose(np.asarray(a - b)[clear], -1e-2 * np.sign(np.asarray(g))[clear], rtol=1e-2)
    # A checkpoint stores the arrays; the optimiser comes back from the state it is restored into.
    tree = step_lib.state_tree(after)
    assert set(tree) == {"step", "params", "opt_state"}
    again = step_lib.from_tree(state, tree)
    assert int(again.step) == 1 and again.tx is state.tx
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), again.params, after.params))
    two, _ = step(again, images, labels, frozen)
    assert int(two.step) == 2
    with pytest.raises(ValueError, match="do not match"):
        step(state, images, labels[:, :8], frozen)
    assert isinstance(step_lib.make_optimiser(schedule, 0.1), optax.GradientTransformation)
