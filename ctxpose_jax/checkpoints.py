"""Saving and loading trained models (parameters + model configuration).

A model directory holds ``params/`` (an orbax-checkpoint, written to a temporary
name and renamed when complete, so a crash never leaves a half-written one) and
``model.json`` (the :class:`~ctxpose_jax.models.ModelConfig` and free-form
metadata such as the image normalisation the model expects), also written
atomically. A segmenter directory is the same with ``segmenter.json``.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from ctxpose_jax.files import write_json_atomically
from ctxpose_jax.models import ModelConfig

__all__ = ["save_model", "load_model", "save_segmenter", "load_segmenter"]

FORMAT_VERSION = 1


def _save(directory, info_name: str, config, params, metadata) -> pathlib.Path:
    directory = pathlib.Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / info_name).exists() or (directory / "params").exists():
        raise FileExistsError(f"{directory} already holds a model; choose another directory")
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory / "params", jax.tree.map(np.asarray, params))
    checkpointer.wait_until_finished()
    write_json_atomically(
        directory / info_name,
        {
            "format_version": FORMAT_VERSION,
            "config": config._asdict(),
            "metadata": metadata or {},
        },
    )
    return directory


def _load(directory, info_name: str, config_type):
    directory = pathlib.Path(directory).resolve()
    info_path = directory / info_name
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not found (is {directory} a ctxpose-jax model directory?)")
    info = json.loads(info_path.read_text())
    if info.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{info_path}: format_version {info.get('format_version')!r}, expected {FORMAT_VERSION}")
    try:
        config = config_type(**info["config"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"{info_path}: field 'config' is malformed ({err})") from err
    params = ocp.StandardCheckpointer().restore(directory / "params")
    return config, params, info.get("metadata", {})


def save_model(directory, config: ModelConfig, params, metadata: dict[str, Any] | None = None) -> pathlib.Path:
    """Writes pose-model ``params`` and ``config`` to ``directory`` (created; must not hold a model)."""
    return _save(directory, "model.json", config, params, metadata)


def load_model(directory):
    """Reads a pose-model directory: ``(config, params, metadata)``."""
    return _load(directory, "model.json", ModelConfig)


def save_segmenter(directory, config, params, metadata: dict[str, Any] | None = None) -> pathlib.Path:
    """Writes a segmenter (:class:`~ctxpose_jax.segmentation.SegmenterConfig`) to ``directory``."""
    return _save(directory, "segmenter.json", config, params, metadata)


def load_segmenter(directory):
    """Reads a segmenter directory: ``(SegmenterConfig, params, metadata)``."""
    from ctxpose_jax.segmentation import SegmenterConfig

    config, params, metadata = _load(directory, "segmenter.json", SegmenterConfig)
    return config._replace(widths=tuple(config.widths)), params, metadata
