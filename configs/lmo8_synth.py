"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth --set objects=../shared/data/lmo/models

``objects`` may be any BOP models directory (PLY in mm with vertex colours). The
data are generated into data/lmo8_synth on the first run and cached. The same
settings as ``demo`` otherwise, with a longer schedule. Not run to the end on
this machine yet.
"""

from ctxpose_jax.config import TrainConfig

from configs import demo


def get_config() -> TrainConfig:
    return demo.get_config()._replace(
        objects="../shared/data/lmo/models",
        data_dir="data/lmo8_synth",
        steps=2000,
        max_train_minutes=0.0,
        eval_every=250,
        checkpoint_every=250,
    )
