"""Trains and evaluates ctxpose-jax.

    python train.py [--config NAME[:VARIANT] | path/to/config.py] [--workdir DIR]
                    [--stage pose|segmenter] [--set PART.FIELD=VALUE ...]

With no arguments: the `demo` experiment (built-in synthetic data, generated on the
first run) in workdir/demo. Fields of ctxpose_jax.config.TrainConfig can be
overridden, e.g. --set optim.steps=500 --set model.mode=densefusion. Rerunning the same
command resumes from the latest checkpoint.

--stage segmenter trains the segmentation network of the same config's data
instead (WORKDIR/segmenter/, used by ctxpose-predict and ctxpose-evaluate next to
WORKDIR/model/; fields segmenter.*).

Multi-host: call with the same arguments on every host after setting
JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID (see docs/training.md, "Devices and hosts").
"""

from __future__ import annotations

import argparse
import os

from ctxpose_jax import __version__, configs
from ctxpose_jax import config as config_lib
from ctxpose_jax.cli import common
from ctxpose_jax.training.train_pose import train_and_evaluate

__all__ = ["main"]


def main(argv=None):
    parser = argparse.ArgumentParser(prog="ctxpose-train", description=__doc__, formatter_class=common.HelpFormatter)
    parser.add_argument(
        "--config",
        default="demo",
        help=f"one of {configs.names()} or a path to a config file, optionally :VARIANT (its get_config argument)",
    )
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")
    parser.add_argument("--workdir", default=None, help="output directory (default: workdir/<config name>)")
    parser.add_argument(
        "--stage",
        default="pose",
        choices=["pose", "segmenter"],
        help="train the pose networks or the segmenter",
    )
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a config field")
    args = parser.parse_args(argv)
    try:
        config = configs.load_config(args.config)
    except ValueError as err:
        parser.error(str(err))
    for assignment in args.set:
        config = config_lib.parse_override(config, assignment)
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        import jax

        jax.distributed.initialize()
    workdir = args.workdir or os.path.join("workdir", configs.workdir_name(args.config))
    if args.stage == "segmenter":
        from ctxpose_jax.training import train_segmenter

        train_segmenter.train_and_evaluate_segmenter(config, workdir)
    else:
        train_and_evaluate(config, workdir)


if __name__ == "__main__":
    main()
