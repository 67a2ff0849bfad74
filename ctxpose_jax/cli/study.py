"""Trains and scores several named configurations alike and writes one table
(:mod:`ctxpose_jax.training.study`).

    ctxpose-study --configs NAME[:VARIANT] [NAME[:VARIANT] ...] [--stage pose|segmenter]
                  [--workdir workdir] [--real DATASET --split SPLIT] [--out DIR] [--set PART.FIELD=VALUE ...]

Each configuration trains into ``WORKDIR/NAME_VARIANT`` (the workdir of ``train.py --config
NAME:VARIANT``), resuming an interrupted run and skipping a finished one, and is scored on its
held-out split and, with ``--real``, on the split ``--split`` of that dataset (the segmenter
needs no depth there; the pose networks are scored with the ground-truth masks). Writes
``OUT/study.md`` and ``OUT/study.json`` (with the machine). Examples::

    ctxpose-study --stage segmenter --real PATH/lmo --split test_rgb --configs lmo8_synth_pretrained \\
        lmo8_synth_pretrained:background lmo8_synth_pretrained:background,photometric
    ctxpose-study --stage pose --configs lmo8_synth:densefusion lmo8_synth lmo8_synth:symmetry_aware
"""

import argparse
import pathlib

from ctxpose_jax import __version__, configs
from ctxpose_jax.cli import common
from ctxpose_jax.training import study

__all__ = ["main"]


def main(argv=None):
    parser = argparse.ArgumentParser(prog="ctxpose-study", description=__doc__, formatter_class=common.HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")
    parser.add_argument(
        "--configs", nargs="+", required=True, metavar="NAME[:VARIANT]", help=f"configurations of {configs.names()}"
    )
    parser.add_argument("--stage", default="pose", choices=study.STAGES, help="what each configuration trains")
    parser.add_argument("--workdir", default="workdir", help="where the configurations' workdirs are")
    parser.add_argument("--real", default=None, metavar="DATASET", help="a BOP dataset to score every run on")
    parser.add_argument("--split", default="test", help="the split of --real")
    parser.add_argument("--out", default=None, help="output directory (default: WORKDIR/study_STAGE)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override for every run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.workdir) / f"study_{args.stage}"
    try:
        rows = study.run_study(args.configs, args.stage, args.workdir, args.real, args.split, args.set,
                               progress=not args.no_progress)  # fmt: skip
    except (ValueError, OSError) as err:
        common.fail(parser, err)
    study.write_study(out, rows, args.stage, args.real, args.split)
    print((out / "study.md").read_text())
    print(f"wrote {out / 'study.md'} and {out / 'study.json'}")
    return rows


if __name__ == "__main__":
    main()
