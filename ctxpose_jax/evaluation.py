"""Scoring pose estimates and segmentations against a dataset's ground truth.

Protocol (LineMOD, as the paper's Table I): ADD for non-symmetric and ADD-S for
symmetric objects, a pose is correct when the error is below ``k`` times the
object diameter (``k = 0.1``). Unlike the reference DenseFusion evaluation, a
ground-truth instance without an estimate (a lost detection) is counted as a
failure, and also reported separately. Also reported: the ADD-S AUC up to 10 cm
(YCB-Video) and BOP's average recalls of MSSD and MSPD. Segmentations
(:func:`evaluate_segmentation`): per-object IoU, precision, recall and detection
rate of the predicted labels against the visible masks.
"""

from __future__ import annotations

import functools
import pathlib
import time
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax import input_pipeline, metrics, steps
from ctxpose_jax.datasets import bop

__all__ = [
    "add_accuracy",
    "pose_scores",
    "evaluation_batches",
    "evaluate_split",
    "score_estimates",
    "evaluate_predictor",
    "evaluate_segmentation",
]

# BOP 2019+ thresholds: MSSD at 5 % .. 50 % of the diameter, MSPD at 5 .. 50 px
# (for 640 px wide images).
MSSD_FRACTIONS = np.arange(0.05, 0.51, 0.05)
MSPD_PIXELS = np.arange(5, 51, 5)


def add_accuracy(errors, lost, diameter: float, k: float = 0.1) -> float:
    """The fraction of instances whose ADD(-S) ``errors`` are below ``k`` diameters;
    ``lost`` instances (no estimate) count as failures."""
    errors, lost = np.asarray(errors), np.asarray(lost, bool)
    return float(np.mean((errors < k * diameter) & ~lost)) if errors.size else 0.0


def pose_scores(R_est, t_est, R_gt, t_gt, K, lost, points, symmetric: bool, sym_R, sym_t, diameter: float,
                k: float = 0.1, image_width: int = 640) -> dict:  # fmt: skip
    """The scores of one object's ``n`` estimates: the one scoring function of
    :func:`score_estimates`, :func:`evaluate_predictor` and the training report.

    Args:
      R_est, t_est, R_gt, t_gt: ``(n, 3, 3)``, ``(n, 3)`` poses (metres).
      K: ``(n, 3, 3)`` cameras; lost: ``(n,)`` instances without an estimate (failures).
      points: ``(V, 3)`` model vertices (metres); symmetric: ADD-S instead of ADD.
      sym_R, sym_t: ``(S, 3, 3)``, ``(S, 3)`` the object's symmetries (for MSSD / MSPD).
      diameter: metres; k: the ADD(-S) threshold in diameters.

    Returns:
      ``add_accuracy`` (ADD(-S) < k d), ``adds_auc`` (ADD-S AUC up to 10 cm),
      ``ar_mssd``, ``ar_mspd`` (BOP's average recalls) and ``median_error_m`` (the
      median ADD(-S), None when over half are lost).
    """
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    R_est, t_est, R_gt, t_gt, K, pts = map(f32, (R_est, t_est, R_gt, t_gt, K, points))
    sym_R, sym_t = f32(sym_R), f32(sym_t)
    lost = np.asarray(lost, bool)
    fail = lambda e: np.where(lost, np.inf, np.asarray(e))
    err = fail((metrics.adds if symmetric else metrics.add)(R_est, t_est, R_gt, t_gt, pts))
    adds = fail(metrics.adds(R_est, t_est, R_gt, t_gt, pts))
    mssd = fail(metrics.mssd(R_est, t_est, R_gt, t_gt, pts, sym_R, sym_t))
    per_camera_mspd = jax.vmap(metrics.mspd, in_axes=(0, 0, 0, 0, 0, None, None, None))
    mspd = fail(per_camera_mspd(R_est, t_est, R_gt, t_gt, K, pts, sym_R, sym_t))
    median = float(np.median(err))
    return {
        "add_accuracy": add_accuracy(err, lost, diameter, k),
        "adds_auc": float(metrics.auc(jnp.asarray(adds), 0.1)),
        "ar_mssd": float(np.mean([np.mean(mssd < f * diameter) for f in MSSD_FRACTIONS])),
        "ar_mspd": float(np.mean([np.mean(mspd < p * image_width / 640) for p in MSPD_PIXELS])),
        "median_error_m": median if np.isfinite(median) else None,
    }


def evaluation_batches(dataset, pipeline: input_pipeline.PipelineConfig, batch_size: int, seed: int):
    """Every instance of ``dataset`` once, in order: ``(indices, Batch)`` pairs (lost
    instances and the last batch's padding are rows with ``valid`` False)."""
    for start in range(0, len(dataset), batch_size):
        idx = list(range(start, min(start + batch_size, len(dataset))))
        samples = [dataset.sample(i, pipeline, np.random.default_rng([seed, i])) for i in idx]
        samples += [input_pipeline.Lost(0, "padding")] * (batch_size - len(idx))
        yield idx, input_pipeline.stack_samples(samples, pipeline)


@functools.lru_cache(maxsize=8)
def _jitted_eval(model, iterations: int, icp_iterations: int, icp_from: int):
    """One compiled evaluation step per model and stage list (validations reuse it)."""
    return jax.jit(
        functools.partial(
            steps.eval_step, model=model, iterations=iterations, icp_iterations=icp_iterations, icp_from=icp_from
        )
    )


def evaluate_split(model, params, dataset, pipeline: input_pipeline.PipelineConfig, iterations: int,
                   batch_size: int = 8, seed: int = 0, icp_iterations: int = 0, icp_from: int = 0) -> dict:  # fmt: skip
    """Errors of a pose model on every instance of ``dataset`` after 0..``iterations``
    refinement steps and, with ``icp_iterations``, after ICP from ``icp_from``
    refinements (:func:`ctxpose_jax.steps.eval_step`, jitted once per stage list).

    ``pipeline`` prepares the samples (``augment`` off; its ``num_model_points`` are
    the points ICP and the errors use), ``seed`` their point choices.

    Returns per instance arrays: ``obj_id``, ``lost``, ``add``/``adds``/``train_distance``/
    ``rotation_error`` (degrees)/``translation_error`` (metres) of shape ``(stages, n)``,
    and ``seconds_per_instance`` of the jitted call (batches after the first, which
    compiles; NaN with a single batch).
    """
    fn = _jitted_eval(model, iterations, icp_iterations, icp_from)
    out = {"add": [], "adds": [], "train_distance": [], "rotation_error": [], "translation_error": []}
    obj_ids, lost, seconds, timed = [], [], 0.0, 0
    for b, (idx, batch) in enumerate(evaluation_batches(dataset, pipeline, batch_size, seed)):
        start = time.perf_counter()
        result = jax.device_get(fn(params, batch))
        if b > 0:  # the first call compiles
            seconds += time.perf_counter() - start
            timed += batch_size
        n = len(idx)
        for k in out:
            out[k].append(np.asarray(result[k])[:, :n])
        obj_ids += [dataset.object_ids[o] for o in batch.obj[:n]]
        lost += list(~batch.valid[:n])
    res = {k: np.concatenate(v, axis=1) for k, v in out.items()}
    res.update(
        obj_id=np.array(obj_ids),
        lost=np.array(lost, bool),
        seconds_per_instance=seconds / timed if timed else float("nan"),
    )
    return res


def _models_dir(dataset: pathlib.Path) -> pathlib.Path:
    for name in ("models_eval", "models"):
        if (dataset / name / "models_info.json").is_file():
            return dataset / name
    raise bop.BopFormatError(f"{dataset}: no models_eval/ or models/ with models_info.json")


def score_estimates(
    dataset, estimates: list[bop.Estimate], split: str = "test", k: float = 0.1, image_width: int = 640
) -> dict:
    """Scores estimates against every GT instance of ``dataset/split``.

    When several estimates exist for one (scene, image, object), the highest-scored
    one is used for the first GT instance of that object (LineMOD has one
    instance per object and image).

    Returns:
      ``{"objects": {obj_id: {...}}, "mean": {...}, "all": {...}}`` where each
      entry has ``instances``, ``lost``, ``add_accuracy`` (ADD(-S) < k d),
      ``adds_auc``, ``ar_mssd``, ``ar_mspd``; ``mean`` averages over objects and
      ``all`` over instances.
    """
    dataset = pathlib.Path(dataset)
    split_dir = dataset / split
    if not split_dir.is_dir():
        raise bop.BopFormatError(f"{split_dir}: split directory not found")
    models_dir = _models_dir(dataset)
    infos = bop.load_models_info(models_dir)
    best = {}
    for e in estimates:
        key = (e.scene_id, e.im_id, e.obj_id)
        if key not in best or e.score > best[key].score:
            best[key] = e

    per_object = defaultdict(lambda: defaultdict(list))
    for scene_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        scene_id = int(scene_dir.name)
        gt = bop.load_scene_gt(scene_dir)
        cameras = bop.load_scene_camera(scene_dir)
        for im_id, instances in gt.items():
            seen = set()
            for inst in instances:
                obj_id = inst["obj_id"]
                if obj_id in seen:
                    continue
                seen.add(obj_id)
                if obj_id not in infos:
                    raise bop.BopFormatError(
                        f"{scene_dir / 'scene_gt.json'}: image {im_id} has object {obj_id} "
                        f"missing from {models_dir / 'models_info.json'}"
                    )
                rows = per_object[obj_id]
                est = best.get((scene_id, im_id, obj_id))
                rows["lost"].append(est is None)
                rows["R_gt"].append(inst["R"])
                rows["t_gt"].append(inst["t"])
                rows["K"].append(cameras[im_id]["K"])
                rows["R_est"].append(np.eye(3) if est is None else est.R)
                rows["t_est"].append(np.zeros(3) if est is None else est.t)

    objects = {}
    for obj_id, rows in sorted(per_object.items()):
        info = infos[obj_id]
        stacked = {n: np.stack(rows[n]) for n in ("R_est", "t_est", "R_gt", "t_gt", "K")}
        scores = pose_scores(
            stacked["R_est"], stacked["t_est"], stacked["R_gt"], stacked["t_gt"], stacked["K"],
            np.asarray(rows["lost"]), bop.load_model_points(models_dir, obj_id), info.symmetric,
            info.sym_R, info.sym_t, info.diameter, k, image_width,
        )  # fmt: skip
        scores.pop("median_error_m")
        objects[obj_id] = {
            "symmetric": info.symmetric,
            "instances": len(rows["lost"]),
            "lost": int(np.sum(rows["lost"])),
            **scores,
        }
    keys = ["add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"]
    n = {o: v["instances"] for o, v in objects.items()}
    total = sum(n.values())
    mean = {key: float(np.mean([v[key] for v in objects.values()])) if objects else 0.0 for key in keys}
    everything = {key: float(sum(v[key] * n[o] for o, v in objects.items()) / max(total, 1)) for key in keys}
    everything.update(instances=total, lost=sum(v["lost"] for v in objects.values()))
    return {"objects": objects, "mean": mean, "all": everything}


class _Rows:
    """Per object, the GT and estimated poses of every instance at every iteration."""

    def __init__(self):
        self.rows = defaultdict(lambda: defaultdict(list))

    def add(self, obj_id, R_gt, t_gt, K, lost, Rs, ts):
        r = self.rows[obj_id]
        r["R_gt"].append(R_gt)
        r["t_gt"].append(t_gt)
        r["K"].append(K)
        r["lost"].append(lost)
        r["Rs"].append(Rs)
        r["ts"].append(ts)


def _scores(rows, dataset, stages, k, image_width) -> dict:
    objects = {}
    for obj_id, r in sorted(rows.items()):
        sym = obj_id in dataset.symmetric_ids
        sym_R, sym_t = metrics.symmetry_transformations(dataset.symmetry_info.get(obj_id, {}), 0.01, 1e-3)
        lost = np.asarray(r["lost"])
        Rs, ts = np.stack(r["Rs"]), np.stack(r["ts"])  # (n, stages, 3, 3), (n, stages, 3)
        per_stage = {
            str(stage): pose_scores(
                Rs[:, j],
                ts[:, j],
                np.stack(r["R_gt"]),
                np.stack(r["t_gt"]),
                np.stack(r["K"]),
                lost,
                dataset.model_vertices[obj_id],
                sym,
                sym_R,
                sym_t,
                dataset.diameters[obj_id],
                k,
                image_width,
            )  # fmt: skip
            for j, stage in enumerate(stages)
        }
        objects[int(obj_id)] = {
            "symmetric": sym,
            "instances": int(len(lost)),
            "lost": int(lost.sum()),
            "iterations": per_stage,
        }
    keys = ["add_accuracy", "adds_auc", "ar_mssd", "ar_mspd"]
    mean = {
        str(it): {
            key: float(np.mean([v["iterations"][str(it)][key] for v in objects.values()])) if objects else 0.0
            for key in keys
        }
        for it in stages
    }
    by_type = {}
    for name, want in (("symmetric", True), ("nonsymmetric", False)):
        of_type = [v["iterations"] for v in objects.values() if v["symmetric"] == want]
        by_type[name] = {
            str(it): float(np.mean([i[str(it)]["add_accuracy"] for i in of_type])) if of_type else None for it in stages
        }
    rotation, translation = {str(it): [] for it in stages}, {str(it): [] for it in stages}
    for obj_id, r in rows.items():
        found = ~np.asarray(r["lost"], bool)
        Rs, ts = np.stack(r["Rs"])[found], np.stack(r["ts"])[found]
        R_gt, t_gt = np.stack(r["R_gt"])[found], np.stack(r["t_gt"])[found]
        for j, it in enumerate(stages):
            translation[str(it)] += np.linalg.norm(ts[:, j] - t_gt, axis=-1).tolist()
            if obj_id not in dataset.symmetric_ids and len(R_gt):
                rotation[str(it)] += np.asarray(metrics.rotation_error(Rs[:, j], R_gt)).tolist()
    median = lambda x: float(np.median(x)) if x else None
    return {
        "objects": objects,
        "mean": mean,
        "mean_by_type": by_type,
        "median_rotation_error_deg_nonsymmetric": {it: median(v) for it, v in rotation.items()},
        "median_translation_error_m": {it: median(v) for it, v in translation.items()},
    }


def evaluate_predictor(
    predictor,
    dataset,
    iterations=(0, 2, 10),
    masks: str = "predicted",
    k: float = 0.1,
    overlay_dir=None,
    overlays: int = 0,
    progress: bool = True,
    results_csv=None,
) -> dict:
    """Runs a :class:`~ctxpose_jax.predict.Predictor` on every frame of ``dataset`` and scores it.

    Per frame, the objects of its ground truth are looked for (``masks="predicted"``:
    the predictor's segmenter; ``"gt"``: the dataset's visible masks); a ground
    truth instance without a pose is a failure, and also counted as ``lost`` with
    its reason. Errors use the dataset's full models, ADD for non-symmetric and
    ADD-S for symmetric objects (< ``k`` diameters), ADD-S AUC up to 10 cm, and
    BOP's MSSD / MSPD average recalls, after each number of refinement
    ``iterations`` (one refinement run to the largest, scored at each) and, when
    the predictor runs ICP, after ICP from the largest (stage ``"N+icp"``).

    ``results_csv``: also write the poses of the last stage as a BOP19 results file
    (:func:`~ctxpose_jax.datasets.bop.write_results_csv`; scene and image ids from the frames'
    BOP or LineMOD paths, the frame's seconds as its time).

    Returns the ``results.json`` dictionary (see ``evaluate.py``).
    """
    import cv2
    from tqdm import tqdm

    from ctxpose_jax import predict as predict_lib
    from ctxpose_jax import visualization

    if masks not in ("predicted", "gt"):
        raise ValueError(f"masks must be 'predicted' or 'gt', got {masks!r}")
    iterations = sorted(set(int(i) for i in iterations))
    stages = [str(i) for i in iterations] + ([f"{max(iterations)}+icp"] if predictor.icp_iterations else [])
    rows_of = iterations + ([-1] if predictor.icp_iterations else [])
    shown = min(iterations, key=lambda i: (i != 2, i))  # overlays show 2 iterations when scored
    groups = dataset.frame_groups()
    picked = (
        set(np.linspace(0, len(groups) - 1, overlays).round().astype(int).tolist()) if overlays and groups else set()
    )
    extents = {o: visualization.box_extents(v) for o, v in dataset.model_vertices.items()}

    def run(frame, instances):
        ids = list(dict.fromkeys(i.obj_id for i in instances))
        given = {i.obj_id: i.mask for i in instances} if masks == "gt" else None
        try:
            return predictor.predict_with_times(frame.rgb, frame.depth, frame.K, ids, given, max(iterations))
        except ValueError as err:  # an unusable frame: every instance is lost, with the reason
            return [predict_lib.Detection(o, None, None, None, None, f"frame unusable: {err}") for o in ids], None

    if groups:  # compile before timing: one untimed call on the first frame
        run(*dataset.frame_instances(groups[0]))
    rows, times, lost_reasons, estimates = _Rows(), [], defaultdict(int), []
    width = None
    written = []
    for g, group in enumerate(tqdm(groups, desc="evaluating", unit="frame", disable=not progress)):
        frame, instances = dataset.frame_instances(group)
        width = frame.rgb.shape[1]
        detections, stage = run(frame, instances)
        if stage is not None:
            times.append(stage)
        if results_csv is not None:
            scene_id, im_id = _frame_ids(frame.source, g)
            seconds = stage.total if stage is not None else -1.0
            estimates += [
                bop.Estimate(scene_id, im_id, d.obj_id, d.confidence, d.rotations[rows_of[-1]],
                             d.translations[rows_of[-1]], seconds)
                for d in detections
                if d.lost is None
            ]  # fmt: skip
        by_id, used = {d.obj_id: d for d in detections}, set()
        for inst in instances:
            d = by_id[inst.obj_id]
            reason = d.lost if inst.obj_id not in used else "another instance of the object took the estimate"
            used.add(inst.obj_id)
            if reason is not None:
                lost_reasons[reason.split(" (")[0]] += 1
                Rs, ts = np.tile(np.eye(3), (len(stages), 1, 1)), np.zeros((len(stages), 3))
            else:
                Rs, ts = d.rotations[rows_of], d.translations[rows_of]
            rows.add(inst.obj_id, inst.R, inst.t, frame.K, reason is not None, Rs, ts)
        if g in picked and overlay_dir is not None:
            overlay_dir.mkdir(parents=True, exist_ok=True)
            at_shown = [d if d.lost else d._replace(R=d.rotations[shown], t=d.translations[shown]) for d in detections]
            image = predict_lib.overlay(
                frame.rgb, frame.K, at_shown, extents, dataset.diameters, [(i.obj_id, i.R, i.t) for i in instances]
            )
            path = overlay_dir / f"{g:05d}_{'_'.join(pathlib.Path(frame.source).parts[-2:])}.png"
            cv2.imwrite(str(path), image[..., ::-1])
            written.append(str(path))
    result = _scores(rows.rows, dataset, stages, k, width or 640)
    if results_csv is not None:
        bop.write_results_csv(results_csv, estimates)
    stage_names = predict_lib.StageTimes._fields
    median = {n: float(np.median([getattr(t, n) for t in times])) if times else float("nan") for n in stage_names}
    median["total"] = float(np.median([t.total for t in times])) if times else float("nan")
    result.update(
        iterations=iterations,
        stages=stages,
        icp_iterations=predictor.icp_iterations,
        masks=masks,
        k=k,
        frames=len(groups),
        instances=sum(v["instances"] for v in result["objects"].values()),
        lost=sum(v["lost"] for v in result["objects"].values()),
        lost_reasons=dict(lost_reasons),
        seconds_per_frame_median=median,
        refinement_iterations_timed=max(iterations),
        overlays=written,
    )
    return result


def _frame_ids(source: str, index: int) -> tuple[int, int]:
    """``(scene_id, im_id)`` of a frame from its BOP (``.../000002/000003``) or LineMOD
    (``.../data/01/0004``) source path; ``(0, index)`` for any other."""
    parts = pathlib.PurePath(source).parts[-2:]
    if len(parts) == 2 and all(p.isdigit() for p in parts):
        return int(parts[0]), int(parts[1])
    return 0, index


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
    :class:`~ctxpose_jax.predict.Predictor` crops). Means are over the objects
    present in the ground truth.

    Args:
      segment: ``(H, W, 3)`` uint8 RGB -> ``(H, W)`` int labels, 0 background and
        ``k + 1`` the object ``dataset.object_ids[k]`` (e.g.
        :meth:`~ctxpose_jax.predict.Predictor.segment`), or ``(labels, confidence)``
        (:func:`~ctxpose_jax.segmentation.labeller` with ``with_confidence``): each
        object's mask then scores its mean confidence in the mask AP (1 without).
      dataset: a :class:`~ctxpose_jax.datasets.base.PoseDataset`.
      picture_dir, pictures: write that many frames (spread over the dataset) as
        :func:`~ctxpose_jax.visualization.segmentation_panel` pictures and the
        confusion matrix as ``confusion.png`` into ``picture_dir``.

    Returns:
      ``{"objects": {obj_id: {"iou", "precision", "recall", "instances", "detected",
      "detection_rate"}}, "mean": {"iou", "precision", "recall", "detection_rate"},
      "background_iou", "mean_iou_with_background", "confusion" (rows true, columns
      predicted, class order background then ``object_ids``), "frames",
      "instances", "min_visib_fract", "iou_threshold", "mask_ap": {"ap", "ap50", "ap75"}
      (COCO's mask AP, pycocotools: one detection per object and frame; instances below
      ``min_visib_fract`` are crowd regions, as ignored), "pictures": [paths]}``.
    """
    import cv2
    from tqdm import tqdm

    from ctxpose_jax import segmentation, visualization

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
        confusion += segmentation.confusion_matrix(predicted, truth, num_classes)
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
    iou = segmentation.intersection_over_union(confusion)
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
        "background_iou": float(iou[0]),
        "mean_iou_with_background": float(np.nanmean(iou)),
        "confusion": confusion.tolist(),
        "frames": len(groups),
        "instances": int(sum(instances.values())),
        "min_visib_fract": min_visib_fract,
        "iou_threshold": iou_threshold,
        "mask_ap": coco.average_precision(),
        "pictures": written,
    }
