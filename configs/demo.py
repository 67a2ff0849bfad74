"""The default experiment: built-in synthetic objects, light encoder, CPU.

    python train.py                      # same as: python train.py --config demo

Generates the built-in synthetic dataset into data/synth on the first run (612
frames at about 4.7 frames/s on 2 cores; cached afterwards), trains the context-aware model and
evaluates it on held-out synthetic scenes (same generator settings, new scenes).
Result on the 2-core development machine: 17.0 min of training (1,600 steps),
0.4 min of evaluation, 11.4 % mean ADD(-S) < 0.1 d after 2 refinement iterations
(symmetric objects 17-54 %, non-symmetric 0 %); see README.md, "Results of the demo".
"""

from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        data="synthetic",
        objects="builtin",
        data_dir="data/synth",
        encoder="light",
        mode="context-aware",
        crop_size=64,
        num_points=256,
        num_model_points=256,
        steps=1600,
        batch_size=8,
        learning_rate=1e-3,
        lr_schedule="cosine",
        decay_margin=0.016,
        refine_margin=0.013,
        refine_start_fraction=0.7,
        eval_every=200,
        checkpoint_every=200,
        max_train_minutes=17.0,
    )
