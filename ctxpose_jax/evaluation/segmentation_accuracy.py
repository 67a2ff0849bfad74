"""Scoring a segmenter's labels against a dataset's visible masks: per-object IoU, precision,
recall and detection rate, COCO's mask AP, pictures of the labels and the confusion matrix."""

from __future__ import annotations

import pathlib
from collections import defaultdict

import numpy as np

from ctxpose_jax.data import readers
from ctxpose_jax.io import checkpoints
from ctxpose_jax.segmentation import semantic

__all__ = ["evaluate_segmentation", "score_segmenter"]


class _CocoMasks:
    """Ground-truth and predicted instance masks of a split, scored as COCO's mask AP (pycocotools)."""

    def __init__(self, object_ids):
        self.object_ids = list(object_ids)
        self.images, self.truth, self.detections = [], [], []

    def add_frame(self, image_id: int, labels: np.ndarray, confidence: np.ndarray | None) -> None:
        from pycocotools import mask as coco_mask

        self.images.append({"id": image_id, "height": labels.shape[0], "width": labels.shape[1]})
        for k, obj_id in enumerate(self.object_ids):
            region = labels == k + 1
            if not region.any():
                continue
            score = float(np.asarray(confidence)[region].mean()) if confidence is not None else 1.0
            rle = coco_mask.encode(np.asfortranarray(region.astype(np.uint8)))
            self.detections.append({"image_id": image_id, "category_id": obj_id, "segmentation": rle, "score": score})

    def add_truth(self, image_id: int, obj_id: int, mask: np.ndarray, ignore: bool) -> None:
        from pycocotools import mask as coco_mask

        rle = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
        self.truth.append({
            "id": len(self.truth) + 1, "image_id": image_id, "category_id": obj_id, "segmentation": rle,
            "area": float(coco_mask.area(rle)), "bbox": coco_mask.toBbox(rle).tolist(), "iscrowd": int(ignore),
        })  # fmt: skip

    def average_precision(self) -> dict:
        """``{"ap", "ap50", "ap75"}``: COCO's mask AP over IoU 0.5:0.95, at 0.5 and at 0.75 (None
        without ground truth). Instances below the visibility bound are crowd regions: a
        detection on one is neither a hit nor a false positive."""
        import contextlib
        import io

        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval

        if not self.truth:
            return {"ap": None, "ap50": None, "ap75": None}
        if not self.detections:
            return {"ap": 0.0, "ap50": 0.0, "ap75": 0.0}
        with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
            truth = COCO()
            truth.dataset = {"images": self.images, "annotations": self.truth,
                             "categories": [{"id": o, "name": str(o)} for o in self.object_ids]}  # fmt: skip
            truth.createIndex()
            scores = COCOeval(truth, truth.loadRes(self.detections), "segm")
            scores.evaluate()
            scores.accumulate()
            scores.summarize()
        ap, ap50, ap75 = (max(float(x), 0.0) for x in scores.stats[:3])
        return {"ap": ap, "ap50": ap50, "ap75": ap75}


def evaluate_segmentation(
    segment,
    dataset,
    min_visib_fract: float = 0.1,
    iou_threshold: float = 0.5,
    picture_dir=None,
    pictures: int = 0,
    progress: bool = True,
) -> dict:
    """Scores a segmenter's labels on every frame of ``dataset`` (which needs no depth).

    The true labels of a frame are the visible masks of all its annotated instances
    (open ``dataset`` with ``min_visib_fract=0`` so that barely visible objects
    are labelled too). Per object, over all frames: IoU, precision and recall of
    its class's pixels; the detection rate is the fraction of its instances at
    least ``min_visib_fract`` visible (BOP's protocol; every instance where the
    dataset has no visibility annotation) whose visible mask the predicted class
    mask overlaps with IoU >= ``iou_threshold`` (the mask the
    :class:`~ctxpose_jax.inference.predictor.Predictor` crops). Means are over the objects
    present in the ground truth.

    Args:
      segment: ``(H, W, 3)`` uint8 RGB -> ``(H, W)`` int labels, 0 background and
        ``k + 1`` the object ``dataset.object_ids[k]`` (e.g.
        :meth:`~ctxpose_jax.inference.predictor.Predictor.segment`), or ``(labels, confidence)``
        (:func:`~ctxpose_jax.segmentation.semantic.labeller` with ``with_confidence``): each
        object's mask then scores its mean confidence in the mask AP (1 without).
      dataset: a :class:`~ctxpose_jax.data.dataset.PoseDataset`.
      picture_dir, pictures: write that many frames (spread over the dataset) as
        :func:`~ctxpose_jax.utils.visualization.segmentation_panel` pictures and the
        confusion matrix as ``confusion.png`` into ``picture_dir``.

    Returns:
      ``{"objects": {obj_id: {"iou", "precision", "recall", "instances", "detected",
      "detection_rate"}}, "mean": {"iou", "precision", "recall", "detection_rate"} (None without objects),
      "background_iou", "mean_iou_with_background" (None without frames), "confusion" (rows true, columns
      predicted, class order background then ``object_ids``), "frames",
      "instances", "min_visib_fract", "iou_threshold", "mask_ap": {"ap", "ap50", "ap75"}
      (COCO's mask AP, pycocotools: one detection per object and frame; instances below
      ``min_visib_fract`` are crowd regions, as ignored), "pictures": [paths]}``.
    """
    import cv2
    from tqdm import tqdm

    from ctxpose_jax.segmentation import semantic
    from ctxpose_jax.utils import visualization

    picture_dir = None if picture_dir is None else pathlib.Path(picture_dir)
    num_classes = len(dataset.object_ids) + 1
    names = ["background"] + [str(o) for o in dataset.object_ids]
    groups = dataset.frame_groups()
    picked = (
        set(np.linspace(0, len(groups) - 1, pictures).round().astype(int).tolist()) if pictures and groups else set()
    )
    confusion = np.zeros((num_classes, num_classes), np.int64)
    instances, detected, written = defaultdict(int), defaultdict(int), []
    coco = _CocoMasks(dataset.object_ids)
    for g, group in enumerate(tqdm(groups, desc="segmentation", unit="frame", disable=not progress)):
        frame, annotated, truth = dataset.frame_labels(group)
        output = segment(frame.rgb)
        predicted, confidence = output if isinstance(output, tuple) else (output, None)
        predicted = np.asarray(predicted)
        if predicted.shape != truth.shape:
            raise ValueError(f"{frame.source}: segment gave labels {predicted.shape} for an image {truth.shape}")
        confusion += semantic.confusion_matrix(predicted, truth, num_classes)
        coco.add_frame(g, predicted, confidence)
        for i, inst in zip(group, annotated, strict=True):
            visib = dataset.visib_fract(i)
            coco.add_truth(g, inst.obj_id, inst.mask, ignore=visib is not None and visib < min_visib_fract)
            if visib is not None and visib < min_visib_fract:
                continue
            instances[inst.obj_id] += 1
            found = predicted == dataset.index_of(inst.obj_id) + 1
            union = np.count_nonzero(found | inst.mask)
            if union and np.count_nonzero(found & inst.mask) / union >= iou_threshold:
                detected[inst.obj_id] += 1
        if g in picked and picture_dir is not None:
            picture_dir.mkdir(parents=True, exist_ok=True)
            path = picture_dir / f"{g:05d}_{'_'.join(pathlib.Path(frame.source).parts[-2:])}.png"
            cv2.imwrite(str(path), visualization.segmentation_panel(frame.rgb, truth, predicted, names)[..., ::-1])
            written.append(str(path))
    iou = semantic.intersection_over_union(confusion)
    inter = np.diag(confusion).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(confusion.sum(0) > 0, inter / confusion.sum(0), 0.0)
        recall = np.where(confusion.sum(1) > 0, inter / confusion.sum(1), np.nan)
    objects = {}
    for k, obj_id in enumerate(dataset.object_ids):
        if confusion[k + 1].sum() == 0:  # never in the ground truth
            continue
        n = instances[obj_id]
        objects[obj_id] = {
            "iou": float(iou[k + 1]),
            "precision": float(precision[k + 1]),
            "recall": float(recall[k + 1]),
            "instances": n,
            "detected": detected[obj_id],
            "detection_rate": detected[obj_id] / n if n else None,
        }
    mean = {
        key: float(np.mean([v[key] for v in objects.values()])) if objects else None
        for key in ("iou", "precision", "recall")
    }
    rates = [v["detection_rate"] for v in objects.values() if v["detection_rate"] is not None]
    mean["detection_rate"] = float(np.mean(rates)) if rates else None
    if picture_dir is not None and groups:
        path = picture_dir / "confusion.png"
        picture_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), visualization.confusion_picture(confusion, names)[..., ::-1])
        written.append(str(path))
    return {
        "objects": objects,
        "mean": mean,
        "background_iou": float(iou[0]) if groups else None,
        "mean_iou_with_background": float(np.nanmean(iou)) if groups else None,
        "confusion": confusion.tolist(),
        "frames": len(groups),
        "instances": int(sum(instances.values())),
        "min_visib_fract": min_visib_fract,
        "iou_threshold": iou_threshold,
        "mask_ap": coco.average_precision(),
        "pictures": written,
    }


def score_segmenter(
    checkpoint, dataset_root, split: str, min_visib_fract: float = 0.1, picture_dir=None, pictures: int = 4,
    progress: bool = True, one_region: bool = True,
) -> dict:  # fmt: skip
    """:func:`evaluate_segmentation` of the segmenter of ``checkpoint`` (a training workdir with
    ``segmenter/``, a model directory or a segmenter directory; no pose model needed) on the
    split ``split`` of the BOP dataset at ``dataset_root`` (no depth needed; missing visible
    masks are rendered from the GT poses). ``one_region`` as
    :func:`~ctxpose_jax.segmentation.semantic.labeller`; the results record it, the
    checkpoint, the dataset and the split."""
    seg_config, params, metadata = checkpoints.load_segmenter(checkpoints.segmenter_directory(checkpoint))
    object_ids = list(metadata.object_ids)
    if readers.detect_kind(dataset_root) == "linemod":
        raise ValueError(f"{dataset_root}: LineMOD's preprocessed frames annotate one object each; use a BOP split")
    dataset = readers.open_dataset(
        dataset_root, split, object_ids=object_ids, min_visib_fract=0.0, render_missing_masks=True, depth_optional=True
    )
    results = evaluate_segmentation(
        semantic.labeller(params, seg_config, one_region, with_confidence=True),
        dataset,
        min_visib_fract=min_visib_fract,
        picture_dir=picture_dir,
        pictures=pictures,
        progress=progress,
    )
    results.update(checkpoint=str(checkpoint), dataset=str(dataset_root), split=split, one_region=one_region)
    return results
