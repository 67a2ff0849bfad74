"""Converts reference DenseFusion checkpoints into a ctxpose-jax model directory.

    python -m ctxpose_jax.convert --estimator pose_model.pth --refiner pose_refine_model.pth \
        --out DIR [--mode densefusion|context-aware]

``.pth`` files are read with PyTorch (the optional extra ``pip install
'ctxpose-jax[torch]'``); ``.npz`` files holding the same state dict (parameter
name -> array) need nothing more. The model expects the reference's image
normalisation (mean/std on 0..255 values); this is recorded in ``model.json``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from ctxpose_jax import __version__, checkpoints, cli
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=cli.HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")
    parser.add_argument("--estimator", required=True, help="reference PoseNet state dict (.pth or .npz)")
    parser.add_argument("--refiner", required=True, help="reference PoseRefineNet state dict (.pth or .npz)")
    parser.add_argument("--out", required=True, help="new model directory")
    parser.add_argument(
        "--mode",
        default="densefusion",
        choices=["densefusion", "context-aware"],
        help="densefusion: the reference as is; context-aware: both heads and refiners from it",
    )
    args = parser.parse_args(argv)
    try:
        estimator = read_state_dict(args.estimator)
        refiner = read_state_dict(args.refiner)
        config, params = densefusion_import.from_densefusion(estimator, refiner, mode=args.mode)
        out = checkpoints.save_model(
            args.out,
            config,
            params,
            checkpoints.ModelMetadata(
                image_normalisation="reference",
                source={
                    "source": "DenseFusion reference checkpoint",
                    "estimator_file": str(args.estimator),
                    "refiner_file": str(args.refiner),
                },
            ),
        )
    except (OSError, RuntimeError, ValueError) as err:
        print(f"convert: {err}", file=sys.stderr)
        return 1
    print(f"wrote {config.mode} model with {config.num_objects} objects to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
