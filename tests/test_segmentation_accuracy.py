"""``segmentation_accuracy.evaluate_segmentation`` on a hand-made two-frame dataset whose
predicted labels overlap the truth by counted pixels: IoU, precision, recall, the detection
rate at its IoU bound, the visibility bound, and COCO's mask AP worked out by hand."""

import re

import numpy as np
import pytest

from ctxpose_jax.data import input_pipeline
from ctxpose_jax.data.dataset import PoseDataset
from ctxpose_jax.evaluation import segmentation_accuracy

H, W = 10, 12
OBJECTS = [3, 7, 9]


def _box(rows, cols):
    mask = np.zeros((H, W), bool)
    mask[rows[0] : rows[1], cols[0] : cols[1]] = True
    return mask


# (frame, obj_id, visible mask, visible fraction)
TRUTH = [
    (0, 3, _box((1, 5), (1, 6)), 0.8),  # 20 pixels
    (0, 7, _box((5, 9), (6, 11)), 0.8),  # 20 pixels
    (1, 3, _box((0, 3), (0, 4)), 0.05),  # 12 pixels, under the visibility bound of 0.1
    (1, 9, _box((4, 10), (4, 10)), 0.5),  # 36 pixels
]


def _predicted(frame):
    labels = np.zeros((H, W), np.int32)
    if frame == 0:
        labels[_box((0, 5), (1, 5))] = 1  # object 3: 16 of its 20 pixels and 4 above it
        labels[_box((5, 9), (6, 8))] = 2  # object 7: 8 of its 20 pixels
    else:
        labels[_box((0, 3), (0, 4))] = 1  # object 3, barely visible: all of it
        labels[_box((4, 7), (4, 10))] = 3  # object 9: 18 of its 36 pixels, IoU exactly 0.5
        labels[_box((9, 10), (0, 3))] = 2  # object 7, not in this frame: 3 background pixels
    return labels


class _Boxes(PoseDataset):
    object_ids = OBJECTS

    def __len__(self):
        return len(TRUTH)

    def frame_key(self, i):
        return (TRUTH[i][0],)

    def visib_fract(self, i):
        return TRUTH[i][3]

    def instance(self, i):
        frame, obj_id, mask, _ = TRUTH[i]
        rgb = np.full((H, W, 3), frame, np.uint8)  # the frame's number, so that a segmenter can tell them apart
        image = input_pipeline.Frame(rgb, np.zeros((H, W), np.float32), np.eye(3), f"data/scene/frame{frame}")
        return image, input_pipeline.Instance(obj_id, mask, (0, 0, W, H), np.eye(3), np.zeros(3))


def _segment(rgb):
    return _predicted(int(rgb[0, 0, 0]))


def _evaluate(segment=_segment, **kwargs):
    return segmentation_accuracy.evaluate_segmentation(segment, _Boxes(), progress=False, **kwargs)


def test_pixel_scores_are_the_counted_overlaps_over_all_frames():
    results = _evaluate()
    objects = results["objects"]
    assert list(objects) == OBJECTS and results["frames"] == 2
    # Object 3: truth 20 + 12 pixels, predicted 20 + 12, of them 16 + 12 right.
    assert objects[3]["iou"] == pytest.approx(28 / 36) and objects[3]["precision"] == pytest.approx(28 / 32)
    assert objects[3]["recall"] == pytest.approx(28 / 32)
    # Object 7: truth 20, predicted 8 + 3 (the 3 in a frame without it), 8 right.
    assert objects[7]["iou"] == pytest.approx(8 / 23) and objects[7]["precision"] == pytest.approx(8 / 11)
    assert objects[7]["recall"] == pytest.approx(8 / 20)
    assert (objects[9]["iou"], objects[9]["precision"], objects[9]["recall"]) == pytest.approx((0.5, 1.0, 0.5))
    assert results["mean"]["iou"] == pytest.approx((28 / 36 + 8 / 23 + 0.5) / 3)
    assert results["mean"]["precision"] == pytest.approx((28 / 32 + 8 / 11 + 1.0) / 3)
    assert results["mean"]["recall"] == pytest.approx((28 / 32 + 8 / 20 + 0.5) / 3)

    truth_background = [~np.any([m for f, _, m, _ in TRUTH if f == frame], 0) for frame in (0, 1)]
    predicted_background = [_predicted(frame) == 0 for frame in (0, 1)]
    inter = sum(np.count_nonzero(t & p) for t, p in zip(truth_background, predicted_background, strict=True))
    union = sum(np.count_nonzero(t | p) for t, p in zip(truth_background, predicted_background, strict=True))
    assert results["background_iou"] == pytest.approx(inter / union)
    per_class = [inter / union, 28 / 36, 8 / 23, 0.5]
    assert results["mean_iou_with_background"] == pytest.approx(np.mean(per_class))
    confusion = np.array(results["confusion"])  # rows true, columns predicted: background, 3, 7, 9
    assert confusion.sum() == 2 * H * W and confusion[1, 1] == 28 and confusion[0, 1] == 4 and confusion[1, 0] == 4
    assert confusion[2, 2] == 8 and confusion[2, 0] == 12 and confusion[0, 2] == 3 and confusion[3, 3] == 18


def test_detection_counts_instances_over_the_visibility_bound_at_iou_at_least_the_bound():
    results = _evaluate()
    objects = results["objects"]
    # The barely visible object 3 of the second frame is no instance; object 7's 8 of 20 pixels
    # (IoU 0.4) miss; object 9's IoU of exactly 0.5 is a detection.
    assert results["instances"] == 3 and results["min_visib_fract"] == 0.1 and results["iou_threshold"] == 0.5
    assert [(objects[o]["instances"], objects[o]["detected"]) for o in OBJECTS] == [(1, 1), (1, 0), (1, 1)]
    assert [objects[o]["detection_rate"] for o in OBJECTS] == [1.0, 0.0, 1.0]
    assert results["mean"]["detection_rate"] == pytest.approx(2 / 3)

    stricter = _evaluate(iou_threshold=0.6)["objects"]
    assert [stricter[o]["detected"] for o in OBJECTS] == [1, 0, 0]
    every = _evaluate(min_visib_fract=0.0)
    assert every["instances"] == 4 and (every["objects"][3]["instances"], every["objects"][3]["detected"]) == (2, 2)
    assert every["objects"][3]["detection_rate"] == 1.0
    # No instance as visible as the bound: no detection rate (None, not 0).
    none = _evaluate(min_visib_fract=0.9)
    assert none["instances"] == 0 and none["mean"]["detection_rate"] is None
    assert all(v["detection_rate"] is None and v["instances"] == 0 for v in none["objects"].values())
    # An instance exactly at the bound counts (object 9 is half visible), in the mask AP too.
    half = _evaluate(min_visib_fract=0.5)
    assert half["instances"] == 3 and half["objects"][9]["instances"] == 1
    assert half["mask_ap"] == _evaluate()["mask_ap"]
    # The pixel scores do not depend on either bound.
    assert every["objects"][3]["iou"] == _evaluate()["objects"][3]["iou"]


def test_mask_ap_is_cocos_worked_out_by_hand():
    # At IoU bound t (0.5, 0.55, ..., 0.95): object 3's one detection (IoU 2/3) is right for the 4
    # bounds up to 0.65 and its detection on the barely visible instance is neither right nor
    # wrong (a crowd region); object 7's two are wrong at every bound; object 9's (IoU 0.5) is
    # right at 0.5 alone. A category's AP is 1 where its one instance is found first, else 0.
    ap = _evaluate()["mask_ap"]
    assert ap["ap"] == pytest.approx((4 / 10 + 0 + 1 / 10) / 3)
    assert ap["ap50"] == pytest.approx((1 + 0 + 1) / 3) and ap["ap75"] == pytest.approx(0.0)


def test_each_objects_region_is_one_detection_scored_by_its_mean_confidence():
    # One detection per object and frame, scored by the mean confidence in its region (1 without).
    def segment(rgb):
        labels = _predicted(int(rgb[0, 0, 0]))
        return labels, np.where(labels == 2, 0.9, 0.2).astype(np.float32)

    coco = segmentation_accuracy._CocoMasks(OBJECTS)
    labels, confidence = segment(np.zeros((H, W, 3), np.uint8))
    coco.add_frame(0, labels, confidence)
    assert [d["category_id"] for d in coco.detections] == [3, 7]
    assert [d["score"] for d in coco.detections] == pytest.approx([0.2, 0.9])
    coco.add_frame(1, labels, None)
    assert [d["score"] for d in coco.detections[2:]] == [1.0, 1.0]
    assert segmentation_accuracy._CocoMasks(OBJECTS).average_precision() == {"ap": None, "ap50": None, "ap75": None}


def test_a_wrong_detection_scored_above_a_right_one_halves_the_precision():
    # Object 9 in both frames: in frame 0 where it is not (12 background pixels), in frame 1 where it is.
    def segment(rgb, wrong_score):
        frame = int(rgb[0, 0, 0])
        labels = np.zeros((H, W), np.int32)
        if frame == 0:
            labels[_box((0, 1), (0, 12))] = 3
        else:
            labels[TRUTH[3][2]] = 3
        return labels, np.where(frame == 0, wrong_score, 0.5) * np.ones((H, W), np.float32)

    first = _evaluate(lambda rgb: segment(rgb, 0.9))["mask_ap"]
    last = _evaluate(lambda rgb: segment(rgb, 0.1))["mask_ap"]
    # COCO's AP over 101 recall points: the wrong detection ranked first leaves precision 1/2 at
    # recall 1 (every point); ranked last, precision 1. Objects 3 and 7 are not found: AP 0.
    assert first["ap50"] == pytest.approx(0.5 / 3) and last["ap50"] == pytest.approx(1.0 / 3)
    assert first["ap"] == pytest.approx(0.5 / 3) and last["ap"] == pytest.approx(1.0 / 3)


def test_labels_of_another_shape_are_refused_naming_the_frame():
    with pytest.raises(ValueError, match=r"frame0: segment gave labels \(10, 11\) for an image \(10, 12\)"):
        _evaluate(lambda rgb: np.zeros((H, W - 1), np.int32))


def test_an_object_never_in_the_truth_is_left_out_of_the_means():
    results = segmentation_accuracy.evaluate_segmentation(_segment, _Subset([0, 1]), progress=False)
    assert list(results["objects"]) == [3, 7]
    assert results["mean"]["iou"] == pytest.approx((16 / 24 + 8 / 20) / 2)
    assert results["mean"]["precision"] == pytest.approx((16 / 20 + 8 / 8) / 2)


def test_pictures_are_spread_over_the_frames_and_the_confusion_matrix_is_drawn(tmp_path):
    import cv2

    results = _evaluate(picture_dir=tmp_path / "all" / "deeper", pictures=2)
    names = [p.rsplit("/", 1)[-1] for p in results["pictures"]]
    assert names == ["00000_scene_frame0.png", "00001_scene_frame1.png", "confusion.png"]  # the source's last two parts
    panel = cv2.imread(results["pictures"][0])
    assert panel.shape[1] == 3 * W and panel.shape[0] > H  # image, truth, prediction side by side, a legend
    one = _evaluate(picture_dir=tmp_path / "one", pictures=1)["pictures"]
    assert [p.rsplit("/", 1)[-1] for p in one] == ["00000_scene_frame0.png", "confusion.png"]
    # Without a count only the confusion matrix; without a folder nothing.
    assert [p.rsplit("/", 1)[-1] for p in _evaluate(picture_dir=str(tmp_path / "none"))["pictures"]] == [
        "confusion.png"
    ]
    assert _evaluate(pictures=2)["pictures"] == []


def test_the_confusion_matrix_counts_pixels_as_integers_and_the_progress_bar_names_its_unit(capsys):
    results = segmentation_accuracy.evaluate_segmentation(_segment, _Boxes())
    confusion = results["confusion"]
    assert len(confusion) == len(OBJECTS) + 1 and all(len(row) == len(OBJECTS) + 1 for row in confusion)
    assert all(type(x) is int for row in confusion for x in row)
    err = capsys.readouterr().err
    assert "segmentation: 100%" in err and "2/2" in err and re.search(r"[\d?]frame/s|s/frame\]", err)
    _evaluate()
    assert capsys.readouterr().err == ""


def test_score_segmenter_reads_the_segmenter_and_the_split_and_records_both(tmp_path):
    import jax
    from test_real_frames import RED, _write_bop

    from ctxpose_jax.data import bop
    from ctxpose_jax.io import checkpoints
    from ctxpose_jax.segmentation import semantic

    root = _write_bop(tmp_path / "bop", "labelled", RED, images=(4, 9))
    config = semantic.SegmenterConfig(num_objects=2, scale=1.0, widths=(4, 8))
    params = semantic.init_params(config, jax.random.PRNGKey(0), (48, 96))
    directory = checkpoints.save_segmenter(tmp_path / "seg", config, params, checkpoints.SegmenterMetadata((2, 1)))
    results = segmentation_accuracy.score_segmenter(directory, root, "labelled", picture_dir=tmp_path / "pictures",
                                                    progress=False)  # fmt: skip
    # Class 1 is object 2: the segmenter's order, not the dataset's.
    dataset = bop.BopDataset(root, "labelled", object_ids=[2, 1], render_missing_masks=True, depth_optional=True)
    direct = segmentation_accuracy.evaluate_segmentation(
        semantic.labeller(params, config, True, with_confidence=True), dataset, progress=False
    )
    assert results["objects"] == direct["objects"] and results["confusion"] == direct["confusion"]
    assert results["mask_ap"] == direct["mask_ap"] and results["min_visib_fract"] == 0.1
    assert results["frames"] == 2 and sum(v["instances"] for v in results["objects"].values()) == 4
    assert (results["checkpoint"], results["dataset"], results["split"]) == (str(directory), str(root), "labelled")
    assert results["one_region"] is True and len(results["pictures"]) == 3  # two frames of four, the confusion
    every = segmentation_accuracy.score_segmenter(directory, root, "labelled", min_visib_fract=0.0, progress=False,
                                                  one_region=False)  # fmt: skip
    assert every["one_region"] is False and every["min_visib_fract"] == 0.0 and every["pictures"] == []
    every_region = semantic.labeller(params, config, False, with_confidence=True)
    assert (
        every["confusion"]
        == segmentation_accuracy.evaluate_segmentation(every_region, dataset, progress=False)["confusion"]
    )
    assert every["confusion"] != results["confusion"]  # the untrained network labels many regions a class
    (tmp_path / "lm" / "data").mkdir(parents=True)
    (tmp_path / "lm" / "models").mkdir()
    (tmp_path / "lm" / "models" / "models_info.yml").write_text("")
    with pytest.raises(ValueError, match="lm: LineMOD's preprocessed frames annotate one object each"):
        segmentation_accuracy.score_segmenter(directory, tmp_path / "lm", "test")


class _Subset(_Boxes):
    """The instances ``indices`` of :data:`TRUTH` alone."""

    def __init__(self, indices):
        self.indices = list(indices)

    def __len__(self):
        return len(self.indices)

    def frame_key(self, i):
        return super().frame_key(self.indices[i])

    def visib_fract(self, i):
        return super().visib_fract(self.indices[i])

    def instance(self, i):
        return super().instance(self.indices[i])


def test_objects_absent_from_the_truth_anywhere_in_the_order_and_an_empty_split():
    # The second frame alone: objects 3 (barely visible) and 9; object 7 is predicted there, never true.
    results = segmentation_accuracy.evaluate_segmentation(_segment, _Subset([2, 3]), progress=False)
    assert list(results["objects"]) == [3, 9] and results["frames"] == 1
    assert results["mean"]["iou"] == pytest.approx((1.0 + 0.5) / 2)
    empty = segmentation_accuracy.evaluate_segmentation(_segment, _Subset([]), progress=False)
    assert empty["objects"] == {} and empty["frames"] == 0 and empty["instances"] == 0
    assert empty["mean"] == {"iou": None, "precision": None, "recall": None, "detection_rate": None}
    assert empty["mask_ap"] == {"ap": None, "ap50": None, "ap75": None}
    assert empty["background_iou"] is None and empty["mean_iou_with_background"] is None


def test_nothing_predicted_scores_zero_and_an_ap_of_zero():
    results = _evaluate(lambda rgb: np.zeros((H, W), np.int32))
    assert all(v["precision"] == v["recall"] == v["iou"] == 0.0 for v in results["objects"].values())
    assert results["mask_ap"] == {"ap": 0.0, "ap50": 0.0, "ap75": 0.0}


def test_the_pictures_are_the_panels_and_the_confusion_picture_in_rgb_order(tmp_path):
    import cv2

    from ctxpose_jax.data import input_pipeline as pipeline
    from ctxpose_jax.utils import visualization

    results = _evaluate(picture_dir=tmp_path, pictures=2)
    names = ["background", "3", "7", "9"]
    for frame, path in enumerate(results["pictures"][:2]):
        rgb = _Boxes().instance(2 * frame)[0].rgb
        truth = pipeline.label_image((H, W), [(OBJECTS.index(o), m) for f, o, m, _ in TRUTH if f == frame])
        expected = visualization.segmentation_panel(rgb, truth, _predicted(frame), names)
        np.testing.assert_array_equal(cv2.imread(path)[..., ::-1], expected)
    confusion = visualization.confusion_picture(np.array(results["confusion"]), names)
    np.testing.assert_array_equal(cv2.imread(results["pictures"][2])[..., ::-1], confusion)
    # The confusion matrix alone, in a folder not there yet.
    alone = _evaluate(picture_dir=tmp_path / "a" / "b")["pictures"]
    assert len(alone) == 1 and alone[0].endswith("a/b/confusion.png")
