"""Evaluates a trained checkpoint on a dataset, scores a BOP results file, or scores a segmenter.

    python evaluate.py --checkpoint DIR --dataset PATH [--split test] [--masks predicted|gt] [--icp 60]
    python evaluate.py --results estimates.csv --dataset PATH
    python evaluate.py --segmentation --checkpoint DIR --dataset PATH --split SPLIT

The same command as ``ctxpose-evaluate`` (:mod:`ctxpose_jax.cli.evaluate`, where the options
and the output files are described; ``--help`` lists them).
"""

from ctxpose_jax.cli.evaluate import main

if __name__ == "__main__":
    main()
