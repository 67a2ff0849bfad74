r"""Converts reference DenseFusion checkpoints into a ctxpose-jax model directory.

    ctxpose-convert --estimator pose_model.pth --refiner pose_refine_model.pth \
        --out DIR [--mode densefusion|context-aware]

``.pth`` files are read with PyTorch (the optional extra ``pip install
'ctxpose-jax[torch]'``); ``.npz`` files holding the same state dict (parameter
name -> array) need nothing more. The model expects the reference's image
normalisation (mean/std on 0..255 values); this is recorded in ``model.json``.
"""

from __future__ import annotations

import argparse
import sys

from ctxpose_jax import __version__
from ctxpose_jax.cli import common
from ctxpose_jax.io import checkpoints
from ctxpose_jax.io.convert import read_state_dict
from ctxpose_jax.models import densefusion_import

__all__ = ["main"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="ctxpose-convert", description=__doc__, formatter_class=common.HelpFormatter)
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
    main()
