"""Releasing a trained model: :func:`release` writes one self-contained directory for users
from a training workdir: the pose model and the segmenter, their parameters in a storage
precision, and a model card (:mod:`ctxpose_jax.io.model_cards`; the command
``ctxpose-release``); :func:`release_segmenter` a directory of the segmenter alone
(e.g. one trained on labelled frames of the user's scene), used beside another release's pose
networks."""

from __future__ import annotations

import json
import pathlib
import shutil

import jax
import numpy as np

from ctxpose_jax.io import checkpoints, model_cards
from ctxpose_jax.segmentation.semantic import stored_params

__all__ = ["release", "release_segmenter"]


def _directory_bytes(path: pathlib.Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _rounding(params, storage_dtype: str) -> dict:
    """Largest change the storage precision makes to any parameter (absolute, and
    relative to the largest magnitude of that parameter)."""
    worst_abs, worst_rel = 0.0, 0.0
    for leaf in jax.tree.leaves(params):
        leaf = np.asarray(leaf)
        if not np.issubdtype(leaf.dtype, np.floating) or leaf.size == 0:
            continue
        change = np.abs(leaf.astype(storage_dtype).astype(np.float32) - leaf)
        worst_abs = max(worst_abs, float(change.max()))
        worst_rel = max(worst_rel, float(change.max() / max(np.abs(leaf).max(), 1e-30)))
    return {"max_abs": worst_abs, "max_rel": worst_rel}


def release(
    workdir,
    out,
    segmenter=None,
    storage_dtype: str = "float16",
    real_segmentation=None,
    name: str | None = None,
    notes=None,
    force: bool = False,
) -> dict:
    """Writes the release directory ``out`` from ``workdir``; returns the sizes and the
    rounding the storage made. ``notes``: a Markdown file of the card's hand-written sections
    (:func:`ctxpose_jax.io.model_cards.notes_sections`). An existing
    ``out`` is refused (``FileExistsError``) unless ``force``, which replaces it whole."""
    location = str(out)
    workdir, out = pathlib.Path(workdir).resolve(), pathlib.Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force (force=True) to replace it")
    model_dir, segmenter_dir = checkpoints.model_directories(workdir)
    if segmenter is not None:
        segmenter_dir = pathlib.Path(segmenter)
    config, params, metadata = checkpoints.load_model(model_dir)
    segmenter = checkpoints.load_segmenter(segmenter_dir) if segmenter_dir is not None else None
    real = model_cards.read_json(pathlib.Path(real_segmentation)) if real_segmentation else None
    notes_text = pathlib.Path(notes).read_text() if notes else None
    sizes = {"model_params": int(sum(np.size(x) for x in jax.tree.leaves(params)))}
    rounding = _rounding(params, storage_dtype)

    def write(staging: pathlib.Path):
        model_points = checkpoints.load_model_points(model_dir)
        checkpoints.save_model(staging / "model", config, params, metadata, storage_dtype, model_points)
        sizes["model_bytes"] = _directory_bytes(staging / "model")
        if segmenter is not None:
            seg_config, seg_params, seg_metadata = segmenter
            checkpoints.save_segmenter(staging / "segmenter", seg_config, seg_params, seg_metadata, storage_dtype)
            sizes["segmenter_params"] = int(sum(np.size(x) for x in jax.tree.leaves(seg_params)))
            sizes["segmenter_bytes"] = _directory_bytes(staging / "segmenter")
            seg_rounding = _rounding(seg_params, storage_dtype)
            rounding.update({k: max(rounding[k], seg_rounding[k]) for k in rounding})
        if (workdir / "config.json").is_file():
            shutil.copyfile(workdir / "config.json", staging / "training_config.json")
        if (workdir / "segmenter_config.json").is_file():
            shutil.copyfile(workdir / "segmenter_config.json", staging / "segmenter_training_config.json")
        seg_config = segmenter[0] if segmenter is not None else None
        card = model_cards.pose_model_card(
            name or out.name, workdir, location, config, seg_config, sizes, rounding, storage_dtype, real, notes_text,
            metadata, where=notes,
        )  # fmt: skip
        (staging / "MODEL_CARD.md").write_text(card)

    checkpoints.replace_directory(out, write)  # written beside OUT, then swapped in
    sizes["total_bytes"] = _directory_bytes(out)
    return {"sizes": sizes, "rounding": rounding}


def release_segmenter(
    workdir, out, storage_dtype: str = "float16", other_results=(), name: str | None = None, notes=None,
    force: bool = False,
) -> dict:  # fmt: skip
    """Writes ``out``: ``segmenter/`` (the segmenter of ``workdir``, a training workdir or a
    segmenter directory, stored in ``storage_dtype``), ``segmenter_training_config.json`` and a
    card saying which real frames it was trained and scored on (``segmenter_results.json``
    beside it) with the scores of ``other_results``: ``(label, path)`` of
    ``evaluate.py --segmentation`` JSON files. ``Predictor.load(pose_dir, segmenter=out)``
    reads it. Returns the sizes and the rounding the storage made."""
    location = str(out)
    workdir, out = pathlib.Path(workdir).resolve(), pathlib.Path(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force (force=True) to replace it")
    seg_dir = checkpoints.segmenter_directory(workdir)
    seg_config, seg_params, seg_metadata = checkpoints.load_segmenter(seg_dir)
    root = seg_dir.parent
    seg_results = model_cards.read_json(root / "segmenter_results.json")
    seg_train = model_cards.read_json(root / "segmenter_config.json")
    other = []
    for label, path in other_results:
        result = model_cards.read_json(pathlib.Path(path))
        if result is None or "mean" not in result:
            raise ValueError(f"{path}: not a segmentation result (evaluate.py --segmentation's JSON)")
        other.append((label, result))
    notes_text = pathlib.Path(notes).read_text() if notes else None
    stored = stored_params(seg_config, seg_params)  # a pretrained backbone's frozen layers come from its package
    sizes = {"segmenter_params": int(sum(np.size(x) for x in jax.tree.leaves(stored)))}
    rounding = _rounding(stored, storage_dtype)

    def write(staging: pathlib.Path):
        checkpoints.save_segmenter(staging / "segmenter", seg_config, seg_params, seg_metadata, storage_dtype)
        sizes["segmenter_bytes"] = _directory_bytes(staging / "segmenter")
        if (root / "segmenter_config.json").is_file():
            shutil.copyfile(root / "segmenter_config.json", staging / "segmenter_training_config.json")
        if seg_results is not None:
            (staging / "segmenter_results.json").write_text(json.dumps(seg_results, indent=1))
        card = model_cards.segmenter_card(name or out.name, location, seg_config, seg_metadata.object_ids, sizes,
                                          rounding, storage_dtype, seg_results, seg_train, other, notes_text,
                                          where=notes)  # fmt: skip
        (staging / "MODEL_CARD.md").write_text(card)

    checkpoints.replace_directory(out, write)
    sizes["total_bytes"] = _directory_bytes(out)
    return {"sizes": sizes, "rounding": rounding}
