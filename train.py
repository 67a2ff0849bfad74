"""Trains and evaluates ctxpose-jax.

    python train.py [--config demo|lmo8_synth|linemod|path/to/config.py] [--workdir DIR]
                    [--stage pose|segmenter] [--set PART.FIELD=VALUE ...]

With no arguments: the `demo` experiment (built-in synthetic data, generated on the
first run) in workdir/demo. Fields of ctxpose_jax.config.TrainConfig can be
overridden, e.g. --set optim.steps=500 --set model.mode=densefusion. Rerunning the same
command resumes from the latest checkpoint.

--stage segmenter trains the segmentation network of the same config's data
instead (WORKDIR/segmenter/, used by ctxpose_jax.predict and evaluate.py next to
WORKDIR/model/; fields segmenter.*).

Multi-host: call with the same arguments on every host after setting
JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID (see README.md).
"""

import argparse
import importlib.util
import os
import pathlib

import ctxpose_jax
from ctxpose_jax import config as config_lib
from ctxpose_jax import train


def load_config(name: str) -> config_lib.TrainConfig:
    """The TrainConfig of ``NAME`` (a module under configs/ or a path) or ``NAME:ARG``
    (that module's ``get_config(ARG)``: a named variant of the experiment)."""
    name, _, arg = name.partition(":")
    path = pathlib.Path(name)
    if not path.suffix:
        path = pathlib.Path(__file__).resolve().parent / "configs" / f"{name}.py"
    if not path.is_file():
        raise SystemExit(f"no config {name!r} (looked for {path})")
    spec = importlib.util.spec_from_file_location(f"configs.{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(arg) if arg else module.get_config()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--config",
        default="demo",
        help="a name under configs/ or a path to a config file, optionally :VARIANT (its get_config argument)",
    )
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {ctxpose_jax.__version__}")
    parser.add_argument("--workdir", default=None, help="output directory (default: workdir/<config name>)")
    parser.add_argument(
        "--stage",
        default="pose",
        choices=["pose", "segmenter"],
        help="train the pose networks (default) or the segmenter",
    )
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a config field")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    for assignment in args.set:
        config = config_lib.parse_override(config, assignment)
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        import jax

        jax.distributed.initialize()
    name, _, variant = args.config.partition(":")
    workdir = args.workdir or os.path.join("workdir", pathlib.Path(name).stem + (f"_{variant}" if variant else ""))
    if args.stage == "segmenter":
        from ctxpose_jax import train_segmenter

        train_segmenter.train_and_evaluate_segmenter(config, workdir)
    else:
        train.train_and_evaluate(config, workdir)


if __name__ == "__main__":
    main()
