"""Poses of the known objects in an RGB-D frame: :class:`Predictor` (files are read by
:mod:`ctxpose_jax.io.frames`, results drawn by :func:`ctxpose_jax.utils.visualization.pose_overlay`).

The pipeline per frame: segmentation (or given masks), then one sample per
object (crop, cloud; :mod:`ctxpose_jax.data.input_pipeline`), then the frame's
objects through the estimator and the refiner in one batched, jitted call (in
context-aware mode one per object type, so that each type's head runs on a whole
batch; the batch is padded to the next of 1, 2, 3, 4, 6, 8, 12, 16, ... so that a handful
of shapes compile). An object the segmenter does not find, or whose mask has too
few valid depth points, is returned with ``lost`` set to the reason, never with a
made-up pose.

Conventions: metres, ``x_cam = R x_model + t``, OpenCV pinhole ``K``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from ctxpose_jax.data import input_pipeline
from ctxpose_jax.data.input_pipeline import largest_region_bbox
from ctxpose_jax.io import checkpoints
from ctxpose_jax.lib3d import icp
from ctxpose_jax.models import PoseBatch, pose_model
from ctxpose_jax.pose import verification as verification_lib
from ctxpose_jax.segmentation import depth_parts, semantic

__all__ = ["Detection", "StageTimes", "Predictor", "sample_model_points"]


class Detection(NamedTuple):
    """One requested or detected object of a frame."""

    obj_id: int
    R: np.ndarray | None  #: (3, 3) model to camera, after the requested refinement (and ICP); None when lost
    t: np.ndarray | None  #: (3,) metres; None when lost
    confidence: float | None  #: the estimator's confidence of the chosen hypothesis
    bbox: tuple | None  #: (x, y, w, h) box the crop came from
    lost: str | None = None  #: why no pose could be estimated (None: estimated)
    #: (stages, 3, 3): before and after each refinement step, then after ICP when the predictor runs it
    rotations: np.ndarray | None = None
    translations: np.ndarray | None = None  #: (stages, 3)
    #: how well the pose explains the depth, in [0, 1] (:func:`ctxpose_jax.lib3d.depth_fit.depth_fit`), the
    #: detection score to threshold; None when the predictor does not verify poses (no model points)
    score: float | None = None
    mask: np.ndarray | None = None  #: (H, W) bool, the mask the object's points came from

    @property
    def detection_score(self) -> float | None:
        """What ranks detections (the BOP results' ``score``): the fit score of a verified pose,
        else the network's confidence."""
        return self.score if self.score is not None else self.confidence

    def to_json(self) -> dict:
        out = {
            "obj_id": self.obj_id,
            "lost": self.lost,
            "bbox": None if self.bbox is None else [int(v) for v in self.bbox],
            "score": self.score,
        }
        if self.lost is None:
            out.update(R=np.asarray(self.R).tolist(), t=np.asarray(self.t).tolist(), confidence=self.confidence)
        return out


class StageTimes(NamedTuple):
    """Seconds spent per stage of one frame (a new batch size's first call includes compilation)."""

    segmentation: float
    preparation: float
    estimation: float
    refinement: float

    @property
    def total(self) -> float:
        return self.segmentation + self.preparation + self.estimation + self.refinement


#: ICP iterations after the refinement when the model's points are known (as in the published figures)
DEFAULT_ICP_ITERATIONS = 60


def _bucket(n: int) -> int:
    """The padded batch size: the smallest of 1, 2, 3, 4, 6, 8, 12, 16, ... (powers of
    two and three times them) that holds ``n``, so padding wastes at most a third."""
    power = 1 << max(n - 1, 0).bit_length()
    return 3 * power // 4 if power >= 4 and 3 * power // 4 >= n else power


class Predictor:
    """Poses of known objects in RGB-D frames, from a trained checkpoint.

    Build with :meth:`load`. ``predict`` is the one entry point; the networks are
    jitted once per padded batch size and refinement count.

    Args:
      model_config, params, metadata: as :func:`ctxpose_jax.io.checkpoints.load_model` returns.
      segmenter: ``(SegmenterConfig, params, metadata)`` or None (then masks must be given).
      iterations: default refinement iterations.
      min_pixels: smallest segmented region taken as a detection.
      icp_iterations: ICP iterations (:func:`ctxpose_jax.lib3d.icp.icp_each`) after the
        refinement, against the observed cloud (0: none).
      model_points: ``{obj_id: (M, 3)}`` model points in metres, the same ``M``
        for every object (needed for ICP; e.g. 1,000 vertices of each model).
      one_region: keep only each object's most confident connected region of the
        segmentation (:func:`ctxpose_jax.segmentation.semantic.one_region_per_object`; scenes
        with at most one instance of each object); False: every pixel of its class.
      verification: with ``model_points``, each object's pose is the best of several hypotheses
        by its fit to the depth (:func:`ctxpose_jax.pose.verification.verified_poses`), and a
        detection whose best score is below ``verification.min_score`` is lost ("no fit to
        depth"); None: the network's single pose, unscored.
    """

    def __init__(
        self,
        model_config,
        params,
        metadata: checkpoints.ModelMetadata,
        segmenter=None,
        iterations: int = 2,
        min_pixels: int = 50,
        seed: int = 0,
        icp_iterations: int = 0,
        model_points: dict | None = None,
        one_region: bool = True,
        verification: verification_lib.VerificationConfig | None = verification_lib.VerificationConfig(),
    ):
        # On the device once: host (NumPy) parameters would be copied in at every call.
        self.model_config, self.params, self.metadata = model_config, jax.device_put(params), metadata
        if not metadata.object_ids or not metadata.crop_size or not metadata.num_points:
            raise ValueError("the model's metadata must name its object ids, crop size and number of points")
        self.object_ids = list(metadata.object_ids)
        self.symmetric_ids = set(metadata.symmetric_ids)
        self.diameters = dict(metadata.diameters)
        self.extents = dict(metadata.extents)
        self.names = dict(metadata.object_names)
        self.iterations, self.min_pixels, self.seed = iterations, min_pixels, seed
        #: the input shapes (and settings) the jitted networks have been called with: a call that
        #: adds one compiled, so its times include compilation
        self.shapes_seen: set = set()
        self.pipeline = input_pipeline.PipelineConfig(
            num_points=metadata.num_points,
            num_model_points=1,
            crop_size=metadata.crop_size,
            reference_normalisation=metadata.image_normalisation == "reference",
        )
        self._model = pose_model(model_config)
        self._initial = jax.jit(self._model.initial_pose)
        self._refine = jax.jit(self._model.refine_pose, static_argnums=3)
        self.icp_iterations = int(icp_iterations)
        self.verification = verification if model_points is not None else None
        if self.verification is not None:
            self.pipeline = self.pipeline._replace(fit_window=self.verification.window)
            self._hypotheses = jax.jit(
                functools.partial(verification_lib.candidate_hypotheses, self._model), static_argnames=("config",)
            )
            self._verify = jax.jit(
                functools.partial(verification_lib.refine_and_score, self._model),
                static_argnames=("config", "iterations", "icp_iterations"),
            )
        if self.icp_iterations or self.verification is not None:
            missing = sorted(set(self.object_ids) - set(int(o) for o in (model_points or {})))
            if missing:
                raise ValueError(f"ICP and verification need model_points of every object; missing: {missing}")
            model_points = {int(o): v for o, v in model_points.items()}
            shapes = {np.shape(model_points[o]) for o in self.object_ids}
            if len(shapes) != 1 or len(next(iter(shapes))) != 2 or next(iter(shapes))[1] != 3:
                raise ValueError(f"model_points must be (M, 3) arrays of one M for every object, got {sorted(shapes)}")
            self._model_points = np.stack([np.asarray(model_points[o], np.float32) for o in self.object_ids])
            self._model_points_source = model_points
            self._icp = jax.jit(functools.partial(icp.icp_each, iterations=max(self.icp_iterations, 1)))
        self._segmenter_source, self.one_region, self._verification_setting = segmenter, one_region, verification
        self.segmenter = None
        if segmenter is not None:
            seg_config, seg_params, seg_meta = segmenter
            seg_params = jax.device_put(seg_params)
            seg_ids = list(seg_meta.object_ids)
            if seg_ids != self.object_ids:
                raise ValueError(f"segmenter objects {seg_ids} differ from the pose model's {self.object_ids}")
            self.segmenter = (seg_config, seg_params)
            self._label = semantic.labeller(seg_params, seg_config, one_region)

    def _type_groups(self, samples) -> list[list[int]]:
        """Indices of the samples that go through the networks as one batch: all of
        them, or in context-aware mode one batch per object type (each type's head
        and refiner then run on a whole batch instead of sample by sample)."""
        if not samples:
            return []
        if self.model_config.mode != "context-aware":
            return [list(range(len(samples)))]
        by_type = {}
        for i, sample in enumerate(samples):
            by_type.setdefault(bool(sample.symmetric), []).append(i)
        return list(by_type.values())

    @classmethod
    def load(cls, checkpoint, iterations: int = 2, segmenter=None, icp_iterations: int | None = None,
             **kwargs) -> Predictor:  # fmt: skip
        """From a training workdir (``model/``, optional ``segmenter/``) or a model directory;
        ``segmenter``: another segmenter directory (or workdir) to use instead of the one beside
        the model (e.g. one trained on labelled frames of the user's scene). The model points a
        model directory carries (:func:`~ctxpose_jax.io.checkpoints.load_model_points`) are used
        for ICP and verification unless ``model_points`` is given; ``icp_iterations`` None: 60
        where there are model points, else 0."""
        model_dir, segmenter_dir = checkpoints.model_directories(checkpoint)
        if segmenter is not None:
            segmenter_dir = checkpoints.segmenter_directory(segmenter)
        config, params, metadata = checkpoints.load_model(model_dir)
        loaded = checkpoints.load_segmenter(segmenter_dir) if segmenter_dir else None
        if kwargs.get("model_points") is None:
            kwargs["model_points"] = checkpoints.load_model_points(model_dir)
        if icp_iterations is None:
            icp_iterations = DEFAULT_ICP_ITERATIONS if kwargs["model_points"] is not None else 0
        return cls(config, params, metadata, loaded, iterations, icp_iterations=icp_iterations, **kwargs)

    def with_icp(self, icp_iterations: int, model_points: dict) -> Predictor:
        """This predictor (same networks) with ICP after the refinement."""
        return self.replace(icp_iterations=icp_iterations, model_points=model_points)

    def replace(self, **changes) -> Predictor:
        """This predictor (same networks) with the given constructor arguments changed
        (``iterations``, ``min_pixels``, ``seed``, ``icp_iterations``, ``model_points``,
        ``one_region``, ``verification``)."""
        settings = dict(
            iterations=self.iterations, min_pixels=self.min_pixels, seed=self.seed, icp_iterations=self.icp_iterations,
            model_points=getattr(self, "_model_points_source", None), one_region=self.one_region,
            verification=self._verification_setting,
        )  # fmt: skip
        unknown = sorted(set(changes) - set(settings))
        if unknown:
            raise TypeError(f"Predictor.replace: unknown settings {unknown}")
        settings.update(changes)
        return Predictor(self.model_config, self.params, self.metadata, self._segmenter_source, **settings)

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        """``(H, W)`` int32 labels of an ``(H, W, 3)`` uint8 image (0: background,
        ``k + 1``: the object of index ``k``)."""
        if self.segmenter is None:
            raise ValueError("this checkpoint has no segmenter (train one with train.py --stage segmenter)")
        return self._label(rgb)

    # -- input checks ------------------------------------------------------------------------
    def _check(self, rgb, depth, K, object_ids, masks):
        rgb, depth, K = np.asarray(rgb), np.asarray(depth), np.asarray(K, np.float64)
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(
                f"depth must be float metres, got {depth.dtype} "
                "(multiply raw depth by its scale, e.g. depth_mm * 0.001)"
            )
        finite_depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        input_pipeline.check_frame(input_pipeline.Frame(rgb, finite_depth, K, "predict input"))
        if object_ids is not None:
            unknown = sorted(set(int(o) for o in object_ids) - set(self.object_ids))
            if unknown:
                raise ValueError(f"unknown object ids {unknown}; the model knows {self.object_ids}")
        if masks is not None:
            for o, m in masks.items():
                if int(o) not in self.object_ids:
                    raise ValueError(f"masks: unknown object id {o}; the model knows {self.object_ids}")
                if np.shape(m) != depth.shape:
                    raise ValueError(f"masks[{o}] must be {depth.shape} like depth, got {np.shape(m)}")
            masks = {int(o): np.asarray(m, bool) for o, m in masks.items()}
        elif self.segmenter is None:
            raise ValueError("this checkpoint has no segmenter (train one with train.py --stage segmenter): pass masks")
        return rgb, finite_depth, K, masks

    # -- the pipeline ------------------------------------------------------------------------
    def _regions(self, rgb, object_ids, masks):
        """obj_id -> (mask, bbox) or a reason string."""
        wanted = [int(o) for o in object_ids] if object_ids is not None else None
        out = {}
        if masks is not None:
            for o in wanted if wanted is not None else sorted(masks):
                m = masks.get(o)
                out[o] = "no mask given" if m is None else (m, largest_region_bbox(m)) if m.any() else "empty mask"
            return out
        regions = semantic.masks_from_labels(self.segment(rgb), len(self.object_ids), self.min_pixels)
        found = {self.object_ids[k]: (r.mask, r.bbox) for k, r in regions.items()}
        for o in wanted if wanted is not None else sorted(found):
            out[o] = found.get(o, "not found by the segmenter")
        return out

    def _candidates(self, regions, depth, segmented: bool):
        """``(obj_id, region or reason, is_part)`` per region, and for a segmenter's region under
        verification also its largest depth-smooth part where that leaves out at least a tenth of
        the region's measured pixels (the verification keeps the better-fitting of the two)."""
        step = self.verification.region_depth_step if self.verification is not None and segmented else 0.0
        for o, region in regions.items():
            yield o, region, False
            if isinstance(region, str) or not step:
                continue
            measured = region[0] & (depth > 0)
            part = depth_parts.largest_smooth_part(measured, depth, step)
            count = int(part.sum())
            if self.min_pixels <= count < 0.9 * int(measured.sum()):
                yield o, (part, input_pipeline.bbox_of(part)), True  # a part is one connected region

    def predict(
        self,
        rgb,
        depth,
        K,
        object_ids: Sequence[int] | None = None,
        masks: dict | None = None,
        iterations: int | None = None,
    ) -> list[Detection]:
        """Poses of the objects in one frame.

        Args:
          rgb: ``(H, W, 3)`` uint8 colour image.
          depth: ``(H, W)`` float depth in metres (0 or non-finite: no measurement).
          K: ``(3, 3)`` camera matrix.
          object_ids: objects to look for (default: every object the segmenter
            finds, or every object of ``masks``).
          masks: ``{obj_id: (H, W) bool}`` visible masks to use instead of the segmenter.
          iterations: refinement iterations (default: the predictor's).

        Returns:
          one :class:`Detection` per object, in ``object_ids`` order (sorted ids otherwise).
        """
        return self.predict_with_times(rgb, depth, K, object_ids, masks, iterations)[0]

    def predict_with_times(self, rgb, depth, K, object_ids=None, masks=None, iterations=None):
        """:meth:`predict` and the frame's :class:`StageTimes` (which include compilation where the
        call grew :attr:`shapes_seen`: call again for the run time alone)."""
        iterations = self.iterations if iterations is None else int(iterations)
        rgb, depth, K, masks = self._check(rgb, depth, K, object_ids, masks)
        if masks is None:
            self.shapes_seen.add(("segmenter", rgb.shape))
        start = time.perf_counter()
        regions = self._regions(rgb, object_ids, masks)
        seg_time = time.perf_counter() - start if masks is None else 0.0

        start = time.perf_counter()
        frame = input_pipeline.Frame(rgb, depth, K, "predict")
        samples, order = [], []
        detections = {}
        for o, region, is_part in self._candidates(regions, depth, segmented=masks is None):
            if isinstance(region, str):
                detections[o] = Detection(o, None, None, None, None, region)
                continue
            mask, bbox = region
            inst = input_pipeline.Instance(o, mask, bbox, np.eye(3), np.zeros(3))
            # One random stream per object: its points do not depend on the other objects of the frame.
            sample = input_pipeline.prepare_sample(
                frame,
                inst,
                None,
                self.object_ids.index(o),
                o in self.symmetric_ids,
                self.pipeline,
                np.random.default_rng([self.seed, o]),
            )
            if isinstance(sample, input_pipeline.Lost):
                if not is_part:
                    reason = sample.kind + (f" ({sample.detail})" if sample.detail else "")
                    detections[o] = Detection(o, None, None, None, bbox, reason, mask=mask)
                continue
            samples.append(sample)
            order.append((o, bbox, mask))
        groups = self._type_groups(samples)
        batches = []
        for group in groups:
            members = [samples[i] for i in group]
            padded = members + [input_pipeline.Lost(0, "padding")] * (_bucket(len(members)) - len(members))
            batch = input_pipeline.stack_samples(padded, self.pipeline)
            self.shapes_seen.add(("pose", bool(members[0].symmetric), len(padded), iterations))
            pose_batch = PoseBatch.from_batch(batch)
            batches.append((group, pose_batch, batch.depth_window))
        prep_time = time.perf_counter() - start
        est_time = ref_time = 0.0
        for group, pose_batch, window in batches:
            start = time.perf_counter()
            v = self.verification
            if v is not None:
                initial = jax.block_until_ready(self._hypotheses(self.params, pose_batch, config=v))
            else:
                initial = jax.block_until_ready(self._initial(self.params, pose_batch))
            est_time += time.perf_counter() - start
            start = time.perf_counter()
            scores = None
            if v is not None:
                points = self._model_points[np.asarray(pose_batch.obj)]
                verified = self._verify(self.params, pose_batch, initial, window, points, config=v,
                                        iterations=iterations, icp_iterations=self.icp_iterations)  # fmt: skip
                Rs, ts, conf, scores = jax.device_get(
                    (verified.rotations, verified.translations, verified.confidence, verified.score)
                )
            else:
                Rs, ts = self._refine(self.params, pose_batch, initial, iterations)
                if self.icp_iterations:
                    fit = self._icp(Rs[-1], ts[-1], pose_batch.points, self._model_points[np.asarray(pose_batch.obj)])
                    Rs = jax.numpy.concatenate([Rs, fit.rotation[None]])
                    ts = jax.numpy.concatenate([ts, fit.translation[None]])
                Rs, ts = jax.device_get((Rs, ts))
                conf = np.asarray(initial.confidence)
            ref_time += time.perf_counter() - start
            for b, i in enumerate(group):
                o, bbox, mask = order[i]
                score = None if scores is None else float(scores[b])
                other = detections.get(o)  # o's other candidate region, scored before this one
                if score is not None and other is not None and other.score is not None and score <= other.score:
                    continue
                if score is not None and score < v.min_score:
                    reason = f"no fit to depth (score {score:.2f} < {v.min_score:g})"
                    detections[o] = Detection(o, None, None, None, bbox, reason, score=score, mask=mask)
                    continue
                detections[o] = Detection(
                    o,
                    Rs[-1, b].astype(np.float64),
                    ts[-1, b].astype(np.float64),
                    float(conf[b]),
                    bbox,
                    None,
                    Rs[:, b],
                    ts[:, b],
                    score,
                    mask,
                )
        ordered = [detections[o] for o in regions]
        return ordered, StageTimes(seg_time, prep_time, est_time, ref_time)


def sample_model_points(vertices: dict, count: int = 1000, seed: int = 0) -> dict:
    """``{obj_id: (count, 3)}`` model points drawn from each object's ``(V, 3)``
    vertices (without replacement where there are enough), for :class:`Predictor`'s ICP."""
    rng = np.random.default_rng(seed)
    return {o: np.asarray(v)[rng.choice(len(v), count, replace=len(v) < count)] for o, v in vertices.items()}
