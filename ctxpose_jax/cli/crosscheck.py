"""Writes scenes of a catalogue drawn by the second, independent renderer
(:mod:`ctxpose_jax.synth.crosscheck`) as a BOP split, to evaluate a model on frames that
its own generator did not draw::

    python -m ctxpose_jax.cli.crosscheck --out data/synth_crosscheck [--objects builtin]
        [--scenes 8] [--frames-per-scene 12] [--seed 0] [--workers 2]
    python evaluate.py --checkpoint workdir/demo --dataset data/synth_crosscheck --masks gt
"""

from __future__ import annotations

import argparse

from ctxpose_jax.cli import common
from ctxpose_jax.synth.crosscheck import generate_crosscheck

__all__ = ["main"]


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m ctxpose_jax.cli.crosscheck",
        description=__doc__,
        formatter_class=common.HelpFormatter,
    )
    parser.add_argument("--out", required=True, help="output dataset directory (split test/)")
    parser.add_argument("--objects", default="builtin", help="'builtin' or a BOP models directory")
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--frames-per-scene", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    args = parser.parse_args(argv)
    n = generate_crosscheck(args.out, args.objects, args.scenes, args.frames_per_scene, args.seed, args.workers)
    print(f"{n} scenes in {args.out}/test")


if __name__ == "__main__":
    main()
