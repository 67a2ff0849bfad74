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

from ctxpose_jax.train import main

if __name__ == "__main__":
    main()
