"""Trains and evaluates ctxpose-jax: the pose networks, or with ``--stage segmenter`` the segmenter.

    python train.py [--config NAME[:VARIANT] | path/to/config.py] [--workdir DIR] [--set PART.FIELD=VALUE ...]

The same command as ``ctxpose-train`` (:func:`ctxpose_jax.cli.train.main`; ``--help`` lists the
options). With no arguments it runs the demo.
"""

from ctxpose_jax.cli.train import main

if __name__ == "__main__":
    main()
