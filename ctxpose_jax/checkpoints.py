"""Saving and loading trained models (parameters + model configuration).

A model directory holds ``params/`` (an orbax-checkpoint, written to a temporary
name and renamed when complete, so a crash never leaves a half-written one) and
``model.json`` (the :class:`~ctxpose_jax.models.ModelConfig` and free-form
metadata such as the image normalisation the model expects), also written
atomically.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from ctxpose_jax.models import ModelConfig

__all__ = ["save_model", "load_model", "write_json_atomically"]

FORMAT_VERSION = 1


def write_json_atomically(path, payload) -> None:
    """Writes JSON to a temporary file beside ``path``, then renames it over ``path``."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def save_model(directory, config: ModelConfig, params, metadata: dict[str, Any] | None = None) -> pathlib.Path:
    """Writes ``params`` and ``config`` to ``directory`` (created; must not hold a model)."""
    directory = pathlib.Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / "model.json").exists() or (directory / "params").exists():
        raise FileExistsError(f"{directory} already holds a model; choose another directory")
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory / "params", jax.tree.map(np.asarray, params))
    checkpointer.wait_until_finished()
    write_json_atomically(directory / "model.json", {
        "format_version": FORMAT_VERSION,
        "config": config._asdict(),
        "metadata": metadata or {},
    })
    return directory


def load_model(directory):
    """Reads a model directory: ``(config, params, metadata)``."""
    directory = pathlib.Path(directory).resolve()
    info_path = directory / "model.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not found (is {directory} a ctxpose-jax model directory?)")
    info = json.loads(info_path.read_text())
    if info.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{info_path}: format_version {info.get('format_version')!r}, expected {FORMAT_VERSION}")
    try:
        config = ModelConfig(**info["config"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"{info_path}: field 'config' is malformed ({err})") from err
    params = ocp.StandardCheckpointer().restore(directory / "params")
    return config, params, info.get("metadata", {})
