"""The segmentation stage: ``train_and_evaluate_segmenter(config, workdir)``.

Trains the segmenter (:mod:`ctxpose_jax.segmentation.training_step`: per-pixel cross-entropy
with object pixels weighted up, Adam, a cosine learning-rate decay after an optional linear
warm-up) on the frames of the config's training split (every annotated object's visible mask;
the synthetic data are generated first if missing) and labelled real frames, augmented here,
then measures the IoU of every class on the
held-out split at full image resolution
(:func:`~ctxpose_jax.evaluation.segmentation_accuracy.evaluate_segmentation`: IoU, precision, recall,
detection rate). Writes into ``WORKDIR``:
``segmenter/`` (for :class:`~ctxpose_jax.inference.predictor.Predictor`),
``segmenter_checkpoints/`` (orbax, atomic; rerunning resumes exactly: the batch
of step ``k`` depends only on the seed and ``k``), ``segmenter_report.md``,
``segmenter_results.json``, ``segmenter_pictures/`` (four held-out frames and
the confusion matrix) and, with ``segmenter.snapshot_every``,
``segmenter_snapshots/step_NNNNNN/`` (the segmenter at those steps).

Needs frames in which every visible object is annotated (BOP datasets and the
synthetic data); LineMOD's preprocessed frames annotate one object each.
"""

from __future__ import annotations

import concurrent.futures
import functools
import pathlib
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ctxpose_jax.config import SegmenterTrainConfig, TrainConfig, to_dict
from ctxpose_jax.data import augment, readers
from ctxpose_jax.data.dataset import PoseDataset
from ctxpose_jax.evaluation import segmentation_accuracy
from ctxpose_jax.io import checkpoints
from ctxpose_jax.models.segmenter import STEMS
from ctxpose_jax.segmentation import semantic
from ctxpose_jax.segmentation import training_step as step_lib
from ctxpose_jax.training import datasets, reports
from ctxpose_jax.training.loop import TrainingLoop
from ctxpose_jax.utils import files

__all__ = [
    "train_and_evaluate_segmenter",
    "real_frames",
    "real_frames_per_batch",
    "optimiser",
    "random_zoom",
    "random_crop",
]


def _datasets(config: TrainConfig):
    if config.data.kind == "linemod":
        raise ValueError(
            "the segmenter trains on fully annotated frames (synthetic or BOP data); LineMOD's "
            "preprocessed frames annotate one object each (use its segnet_results: split 'eval')"
        )
    if config.data.kind == "synthetic":
        datasets.generate_synthetic(config.data, config.progress)
    # Every annotated instance labels its pixels, however little of it is visible.
    every = config.data._replace(min_visib_fract=0.0)
    return datasets.open_split(every, every.train_split), datasets.open_split(every, every.test_split)


def real_frames_per_batch(segmenter: SegmenterTrainConfig) -> int:
    """How many of a batch's frames are real (``segmenter.real``; 0 without real frames)."""
    real = segmenter.real
    if not real.root:
        return 0
    if not 0.0 < real.share <= 1.0:
        raise ValueError(f"segmenter.real.share must be in (0, 1], got {real.share}")
    count = int(round(real.share * segmenter.batch_size))
    if count == 0:
        raise ValueError(
            f"segmenter.real.share {real.share} of a batch of {segmenter.batch_size} frames rounds to no real frame"
        )
    return count


def _open_real(real, split, object_ids, image_ids):
    return readers.open_dataset(real.root, split, kind="bop", object_ids=object_ids, min_visib_fract=0.0,
                                render_missing_masks=True, depth_optional=True, image_ids=image_ids)  # fmt: skip


def real_frames(real, object_ids) -> tuple[list, list]:
    """``(train, test)`` lists of ``(dataset, frame group, (split, scene_id, im_id))`` of the labelled
    real frames ``real`` (:class:`~ctxpose_jax.config.RealFramesConfig`) names, labelled with the
    renders' ``object_ids``: ``train_ids`` (every image not in ``test_ids`` when empty), of them
    ``count`` evenly spaced in id order, and ``test_ids``."""
    if not real.root:
        return [], []
    train_ids, test_ids = {int(i) for i in real.train_ids}, {int(i) for i in real.test_ids}
    if train_ids & test_ids:
        raise ValueError(f"segmenter.real: images {sorted(train_ids & test_ids)} are in both train_ids and test_ids")
    if real.count < 0:
        raise ValueError(f"segmenter.real.count must be >= 0 (0: every training image), got {real.count}")
    if not 0.0 <= real.paste <= 1.0:
        raise ValueError(f"segmenter.real.paste must be a probability in [0, 1], got {real.paste}")
    if not real.splits:
        raise ValueError("segmenter.real.splits names no split")
    train, test = [], []
    for split in real.splits:
        everything = _open_real(real, split, object_ids, None)
        ids = {everything.frame_key(group[0])[1] for group in everything.frame_groups()}
        missing = (train_ids | test_ids) - ids
        if len(real.splits) == 1 and missing:
            raise ValueError(f"{pathlib.Path(real.root) / split}: no images {sorted(missing)} (segmenter.real)")
        chosen = (train_ids or ids - test_ids) & ids
        for ids_, out in ((chosen, train), (test_ids & ids, test)):
            if ids_:
                ds = _open_real(real, split, object_ids, ids_)
                out += [(ds, g, (split, *ds.frame_key(g[0]))) for g in ds.frame_groups()]
    if not train:
        raise ValueError(f"segmenter.real: no training image in {real.root} {list(real.splits)}")
    if real.count:
        if real.count > len(train):
            raise ValueError(f"segmenter.real.count {real.count} is more than the {len(train)} training images")
        train = [train[i] for i in np.linspace(0, len(train) - 1, real.count).round().astype(int)]
    return train, test


def random_zoom(rgb: np.ndarray, labels: np.ndarray, rng: np.random.Generator, zoom: float):
    """``(rgb, labels)`` zoomed by a log-uniform factor in ``[1 / (1 + zoom), 1 + zoom]``
    about a random pixel, which moves to a random place (the same map for both;
    bilinear colour, nearest labels, edges reflected so that no blank border
    appears). Objects then appear at the sizes and places of nearer and farther
    views than the rendered ones."""
    if rgb.shape[:2] != labels.shape:
        raise ValueError(f"rgb {rgb.shape} and labels {labels.shape} differ in size")
    if zoom <= 0:
        return rgb, labels
    h, w = labels.shape
    factor = float(np.exp(rng.uniform(-np.log1p(zoom), np.log1p(zoom))))
    centre, target = rng.uniform((0, 0), (w, h)), rng.uniform((0, 0), (w, h))
    affine = np.array([[factor, 0, 0], [0, factor, 0]], np.float64)
    affine[:, 2] = target - factor * centre
    border = cv2.BORDER_REFLECT_101
    return (
        cv2.warpAffine(rgb, affine, (w, h), flags=cv2.INTER_LINEAR, borderMode=border),
        # float32 carries the class numbers exactly (warpAffine takes no int32 image)
        cv2.warpAffine(labels.astype(np.float32), affine, (w, h), flags=cv2.INTER_NEAREST, borderMode=border).astype(
            labels.dtype
        ),
    )


def random_crop(image: np.ndarray, labels: np.ndarray, rng: np.random.Generator, crop: tuple[int, int]):
    """The same random ``crop = (h, w)`` window of ``image`` ``(H, W, C)`` and
    ``labels`` ``(H, W)``, every position equally likely."""
    if image.shape[:2] != labels.shape:
        raise ValueError(f"image {image.shape} and labels {labels.shape} differ in size")
    (h, w), (height, width) = crop, labels.shape
    if h > height or w > width:
        raise ValueError(f"crop {tuple(crop)} is larger than the image {labels.shape}")
    y, x = int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))
    return image[y : y + h, x : x + w], labels[y : y + h, x : x + w]


def _check_crop(crop, multiple: int, size: tuple[int, int] | None = None) -> None:
    if not crop:
        return
    if len(crop) != 2 or any(not isinstance(c, int) or c <= 0 or c % multiple for c in crop):
        raise ValueError(f"segmenter.crop must be () or (h, w) with positive multiples of {multiple}, got {crop!r}")
    if size is not None and (crop[0] > size[0] or crop[1] > size[1]):
        raise ValueError(f"segmenter.crop {tuple(crop)} is larger than the network's image {size} at this scale")


def _check_colour_jitter(jitter) -> None:
    values = tuple(jitter)
    if len(values) != 4 or not all(0 <= v < 1 for v in values[:3]) or not 0 <= values[3] <= 0.5:
        raise ValueError(
            "segmenter.colour_jitter must be (brightness, contrast, saturation, hue) with the first three in "
            f"[0, 1) and the hue in [0, 0.5], got {jitter}"
        )


def _batch(renders, real, config: TrainConfig, size, step: int):
    """Frames and labels of step ``step``: :func:`real_frames_per_batch` of them drawn from ``real``
    (:func:`real_frames`' training list), the others from ``renders`` ``(dataset, frame groups)``;
    zoom, colour jitter, photometric chain, grey and crop apply to both, photograph backgrounds to
    the renders only (a real frame's surroundings are what the segmenter must learn as background),
    objects of a real training frame pasted over either (``segmenter.real.paste``) after the zoom."""
    rng = np.random.default_rng([config.seed, step])
    seg = config.segmenter
    dataset, groups = renders
    n_real = real_frames_per_batch(seg) if real else 0
    n_renders = seg.batch_size - n_real
    picks = [(dataset, groups[g], False) for g in rng.choice(len(groups), n_renders, replace=len(groups) < n_renders)]
    if n_real:
        picks += [(real[g][0], real[g][1], True) for g in rng.choice(len(real), n_real, replace=len(real) < n_real)]
    images, labels = [], []
    for source, group, is_real in picks:
        frame, _, full = source.frame_labels(group)
        rgb, full = random_zoom(frame.rgb, full, rng, seg.zoom)
        if not is_real and seg.photograph_background > 0 and rng.uniform() < seg.photograph_background:
            rgb = augment.photograph_background(rgb, full, rng)
        if real and seg.real.paste > 0 and rng.uniform() < seg.real.paste:
            donor, donor_group, _ = real[int(rng.integers(len(real)))]
            donor_frame, _, donor_labels = donor.frame_labels(donor_group)
            rgb, full = augment.paste_instances(rgb, full, donor_frame.rgb, donor_labels, rng)
        if config.pipeline.augment:
            rgb = augment.colour_jitter(rgb, rng, seg.colour_jitter)
            if seg.photometric > 0 and rng.uniform() < seg.photometric:
                rgb = augment.photometric(rgb, rng)
            if seg.greyscale > 0 and rng.uniform() < seg.greyscale:
                rgb = np.repeat(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=-1)
        image, label = semantic.prepare_image(rgb, size), semantic.resize_labels(full, size)
        if seg.crop:
            image, label = random_crop(image, label, rng, tuple(seg.crop))
        images.append(image)
        labels.append(label)
    return np.stack(images), np.stack(labels)


class _FrameList(PoseDataset):
    """The frames of :func:`real_frames`' list, possibly of several datasets, as one dataset to score."""

    def __init__(self, frames):
        first = frames[0][0]
        self.object_ids, self._frames_list = list(first.object_ids), frames
        self._index = [(k, i) for k, (_, group, _) in enumerate(frames) for i in group]

    def __len__(self):
        return len(self._index)

    def _at(self, i):
        k, j = self._index[i]
        return self._frames_list[k][0], j

    def instance(self, i):
        ds, j = self._at(i)
        return ds.instance(j)

    def frame_key(self, i):
        return self._frames_list[self._index[i][0]][2]

    def visib_fract(self, i):
        ds, j = self._at(i)
        return ds.visib_fract(j)


def _class_weights(dataset, groups, config: TrainConfig, size, num_classes: int) -> np.ndarray:
    """The loss's class weights: background 1 and every object ``segmenter.object_weight``,
    or with ``segmenter.balance`` :func:`~ctxpose_jax.segmentation.semantic.balanced_class_weights`
    of the training frames' label pixels at the network's size."""
    if not config.segmenter.balance:
        return np.array([1.0] + [config.segmenter.object_weight] * (num_classes - 1), np.float32)
    counts = np.zeros(num_classes, np.int64)
    for group in groups:
        labels = semantic.resize_labels(dataset.frame_labels(group)[2], size)
        counts += np.bincount(labels.ravel(), minlength=num_classes)[:num_classes]
    return semantic.balanced_class_weights(counts, config.segmenter.object_weight)


def optimiser(seg: SegmenterTrainConfig) -> optax.GradientTransformation:
    """The optimiser ``seg`` describes (:func:`~ctxpose_jax.segmentation.training_step.make_optimiser`
    on its learning-rate schedule; the fine-tuned backbone layers at ``backbone_learning_rate``)."""
    schedule = step_lib.learning_rate_schedule(seg.learning_rate, seg.steps, seg.warmup_steps)
    tuned = seg.network.backbone != "none" and seg.finetune_blocks > 0
    return step_lib.make_optimiser(schedule, seg.backbone_learning_rate if tuned else None)


def train_and_evaluate_segmenter(config: TrainConfig, workdir) -> dict:
    """Trains the segmenter (resuming from ``WORKDIR/segmenter_checkpoints``),
    evaluates it on the test split and writes the report. Returns the results."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if config.segmenter.network.stem not in STEMS:
        raise ValueError(f"segmenter.network.stem must be one of {STEMS}, got {config.segmenter.network.stem!r}")
    seg = config.segmenter
    probe = seg.network._replace(num_objects=1, widths=tuple(seg.network.widths))
    multiple = semantic.network(probe).size_multiple
    _check_crop(config.segmenter.crop, multiple)
    _check_colour_jitter(config.segmenter.colour_jitter)
    if config.segmenter.finetune_blocks < 0 or not config.segmenter.backbone_learning_rate > 0:
        raise ValueError(
            f"segmenter.finetune_blocks must be >= 0 and segmenter.backbone_learning_rate > 0, got "
            f"{config.segmenter.finetune_blocks} and {config.segmenter.backbone_learning_rate}"
        )
    for name in ("greyscale", "photograph_background", "photometric"):
        if not 0.0 <= getattr(config.segmenter, name) <= 1.0:
            raise ValueError(f"segmenter.{name} must be a probability in [0, 1], got {getattr(config.segmenter, name)}")
    if config.segmenter.snapshot_every < 0:
        raise ValueError(f"segmenter.snapshot_every must be >= 0 (0: none), got {config.segmenter.snapshot_every}")
    if not 0 <= seg.warmup_steps < max(seg.steps, 1):  # refused before any data is read
        raise ValueError(
            f"segmenter.warmup_steps must be in [0, segmenter.steps={max(seg.steps, 1)}), got {seg.warmup_steps}"
        )
    real_frames_per_batch(config.segmenter)  # and a bad share of real frames
    files.write_json_atomically(workdir / "segmenter_config.json", to_dict(config))
    train_ds, test_ds = _datasets(config)
    groups = train_ds.frame_groups()
    real_train, real_test = real_frames(seg.real, train_ds.object_ids)
    first, _ = train_ds.frame_instances(groups[0])
    size = semantic.network_size(*first.depth.shape, seg.network.scale, multiple)
    _check_crop(config.segmenter.crop, multiple, size)
    seg_config = probe._replace(num_objects=len(train_ds.object_ids))
    net = semantic.network(seg_config)
    params, frozen = step_lib.split_trainable(
        semantic.init_params(seg_config, jax.random.PRNGKey(config.seed), size), seg.finetune_blocks,
        seg_config.backbone,
    )  # fmt: skip
    state = step_lib.init_state(params, optimiser(seg))
    loop = TrainingLoop(workdir / "segmenter_checkpoints", workdir / "segmenter_metrics.jsonl", seg.steps,
                        config.checkpoint_every, config.max_train_minutes, config.progress, "segmenter",
                        workdir / "tensorboard" / "segmenter" if config.tensorboard else None)  # fmt: skip
    meta = {}
    restored = loop.restore(step_lib.state_tree(state))
    if restored is not None:
        tree, meta = restored
        state = step_lib.from_tree(state, tree)
        print(f"resumed the segmenter from step {int(state.step)} of {workdir}", flush=True)

    class_weights = _class_weights(train_ds, groups, config, size, seg_config.num_objects + 1)
    train_step = jax.jit(
        functools.partial(step_lib.train_step, net=net, class_weights=jnp.asarray(class_weights)),
        donate_argnums=0,
    )

    def save(step):
        checkpoints.save_state(
            loop.manager, step, step_lib.state_tree(state), dict(meta, train_seconds=loop.train_seconds)
        )

    def export(directory, step):
        checkpoints.export_segmenter(
            directory,
            seg_config,
            jax.device_get(step_lib.merge_params(state.params, frozen)),
            checkpoints.SegmenterMetadata(tuple(train_ds.object_ids), tuple(first.depth.shape), step),
        )

    start = int(state.step)
    every = seg.snapshot_every
    # The next batch is prepared in a thread while the step runs (a batch depends only on the seed and its step).
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as prefetch:
        renders = (train_ds, groups)
        next_batch = prefetch.submit(_batch, renders, real_train, config, size, start) if start < seg.steps else None
        for step in loop.steps(start, save):
            images, labels = next_batch.result()
            if step < seg.steps:
                next_batch = prefetch.submit(_batch, renders, real_train, config, size, step)
            state, loss = train_step(state, images, labels, frozen)
            loss = float(loss)
            if not np.isfinite(loss):
                raise FloatingPointError(f"segmenter: non-finite loss at step {step}")
            loop.record(step, {"loss": loss}, {"loss": f"{loss:.4f}"})
            # Before the checkpoint: a run resumed after a crash between the two exports the snapshot again.
            if every and step % every == 0 and step < seg.steps:  # the last step's is segmenter/
                export(workdir / "segmenter_snapshots" / f"step_{step:06d}", step)
            if loop.checkpoint_due(step):
                save(step)
    meta["train_seconds"] = loop.close()
    step = int(state.step)

    eval_start = time.perf_counter()
    label = semantic.labeller(
        step_lib.merge_params(state.params, frozen), seg_config, one_region=True, with_confidence=True
    )
    results = segmentation_accuracy.evaluate_segmentation(
        label, test_ds, picture_dir=workdir / "segmenter_pictures", pictures=4, progress=config.progress
    )
    if real_test:
        results["real"] = segmentation_accuracy.evaluate_segmentation(
            label, _FrameList(real_test), picture_dir=workdir / "segmenter_pictures" / "real", pictures=4,
            progress=config.progress,
        )  # fmt: skip
    results.update(
        train_seconds=meta["train_seconds"],
        eval_seconds=time.perf_counter() - eval_start,
        steps=config.segmenter.steps,
        steps_trained=step,
        split=config.data.test_split,
        class_weights=class_weights.tolist(),
        one_region=True,
        real_frames={
            "root": seg.real.root,
            "share": real_frames_per_batch(seg) / seg.batch_size,
            "train": [list(key) for _, _, key in real_train],
            "test": [list(key) for _, _, key in real_test],
        },
    )
    text = reports.segmenter_report(results, config)
    (workdir / "segmenter_report.md").write_text(text)
    files.write_json_atomically(workdir / "segmenter_results.json", results)
    export(workdir / "segmenter", step)
    if config.progress:
        print(text)
    return results
