"""Main job of ctxpose-jax.

    python train.py [--workdir WORKDIR] [--cases N] [--steps N] [--seed N]

Until the synthetic dataset and the network training loop land, this runs the
library's end-to-end geometric job (ctxpose_jax.fitting_demo): random poses of
procedural objects, partial noisy clouds, pose fitting with the differentiable
losses, and an ADD(-S) < 0.1 d report in WORKDIR/report.md.
"""

import argparse

from ctxpose_jax import fitting_demo


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", default="workdir", help="where report.md and results.json go")
    parser.add_argument("--cases", type=int, default=100, help="poses per object")
    parser.add_argument("--steps", type=int, default=150, help="optimiser steps per pose")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    args = parser.parse_args(argv)
    fitting_demo.run(args.workdir, n_cases=args.cases, steps=args.steps, seed=args.seed)


if __name__ == "__main__":
    main()
