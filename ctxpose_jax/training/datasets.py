"""The datasets of a configuration: one place that turns a
:class:`~ctxpose_jax.config.DataConfig` into readers, used by ``train``,
``train_segmenter`` and ``evaluate.py``.

``kind`` ``"synthetic"`` generates the built-in (or given) objects' scenes into
``root`` on first use (:mod:`ctxpose_jax.synth`) and reads them as BOP data;
``"bop"`` reads a BOP dataset; ``"linemod"`` DenseFusion's ``Linemod_preprocessed``
layout. :func:`ctxpose_jax.data.readers.detect_kind` tells the last two apart by their layout.
"""

from __future__ import annotations

from ctxpose_jax.config import DataConfig
from ctxpose_jax.data import readers
from ctxpose_jax.data.dataset import PoseDataset

__all__ = ["KINDS", "generate_synthetic", "open_split", "open_splits"]

KINDS = ("synthetic", "bop", "linemod")


def generate_synthetic(data: DataConfig, progress: bool = False) -> None:
    """Renders the missing frames of the synthetic train / val / test splits into ``data.root``."""
    from ctxpose_jax.synth import writer

    plan = [
        (data.train_split, data.synth_train_scenes),
        (data.val_split, data.synth_val_scenes),
        (data.test_split, data.synth_test_scenes),
    ]
    for offset, (split, scenes) in enumerate(plan):
        # Held-out splits are new scenes from the same generator settings: other
        # scene ids (and so other random streams), never an easier variant.
        gen = writer.GenerationConfig(
            objects=data.objects,
            scenes=scenes,
            frames_per_scene=data.synth_frames_per_scene,
            seed=data.synth_seed,
            split=split,
            first_scene=offset * 100000,
            scene=data.scene,
        )
        writer.generate(data.root, gen, progress=progress)


def open_split(
    data: DataConfig, split: str, object_ids=None, render_missing_masks: bool = False, depth_optional: bool = False
) -> PoseDataset:
    """The reader of one split (nothing is generated; see :func:`open_splits`).

    Args:
      data: where and what; ``symmetric_ids``, ``min_visib_fract`` and (LineMOD,
        validation split) ``linemod_test_stride`` apply.
      split: split directory (BOP) or list (LineMOD: ``train``, ``test``, ``eval``).
      object_ids: objects to read (default: all; LineMOD: those present).
      render_missing_masks: BOP data without ``mask_visib/`` get masks rendered
        from the GT poses.
      depth_optional: BOP scenes without ``depth/`` are read with zero depth (see
        :class:`~ctxpose_jax.data.bop.BopDataset`; segmentation needs none).
    """
    if data.kind not in KINDS:
        raise ValueError(f"data.kind must be one of {KINDS}, got {data.kind!r}")
    return readers.open_dataset(
        data.root,
        split,
        kind="bop" if data.kind == "synthetic" else data.kind,
        object_ids=object_ids,
        symmetric_ids=data.symmetric_ids,
        min_visib_fract=data.min_visib_fract,
        linemod_test_stride=data.linemod_test_stride if split == data.val_split else 1,
        render_missing_masks=render_missing_masks,
        depth_optional=depth_optional,
    )


def open_splits(data: DataConfig, progress: bool = False) -> tuple[PoseDataset, PoseDataset, PoseDataset]:
    """``(train, val, test)`` readers, generating synthetic data first if missing."""
    if data.kind == "synthetic":
        generate_synthetic(data, progress)
    return open_split(data, data.train_split), open_split(data, data.val_split), open_split(data, data.test_split)
