"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth --set objects=../shared/data/lmo/models

``objects`` may be any BOP models directory (PLY in mm with vertex colours). The
data are generated into data/lmo8_synth on the first run and cached.
"""

from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        data="synthetic",
        objects="../shared/data/lmo/models",
        data_dir="data/lmo8_synth",
        encoder="light",
        mode="context-aware",
        crop_size=64,
        num_points=256,
        num_model_points=256,
        steps=4000,
        batch_size=8,
        learning_rate=1e-3,
        lr_schedule="cosine",
        refine_start_fraction=0.75,
        eval_every=400,
        checkpoint_every=400,
    )
