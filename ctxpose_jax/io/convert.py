"""Reading the reference DenseFusion's state dicts: :func:`read_state_dict` reads ``.pth``
files with PyTorch (the ``torch`` extra) and ``.npz`` files of the same arrays without it
(the command that converts them into a model directory: ``ctxpose-convert``,
:mod:`ctxpose_jax.cli.convert`)."""

from __future__ import annotations

import pathlib

import numpy as np

from ctxpose_jax.models import densefusion_import


def read_state_dict(path) -> dict[str, np.ndarray]:
    """A state dict (name -> float32 array) from ``.pth`` (needs torch) or ``.npz``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")
    if path.suffix == ".npz":
        with np.load(path) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    try:
        import torch
    except ImportError as err:
        raise RuntimeError(
            f"{path}: reading PyTorch checkpoints needs torch, which is not installed; "
            "install it (pip install 'ctxpose-jax[torch]') or pass an .npz of the state dict"
        ) from err
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise densefusion_import.DenseFusionImportError(f"{path}: expected a state dict, got {type(state).__name__}")
    # The reference saves DataParallel-free state dicts; strip a 'module.' prefix if present.
    return {k.removeprefix("module."): v.detach().cpu().numpy() for k, v in state.items()}
