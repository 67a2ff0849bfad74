"""The default experiment: built-in synthetic objects, light encoder, CPU.

    python train.py                      # same as: python train.py --config demo

Generates the built-in synthetic dataset into data/synth on the first run (612
frames; cached afterwards), trains the context-aware model and evaluates it on
held-out synthetic scenes (same generator settings, new scenes).

The recipe of docs/learning.md on top of the paper's networks: the centred cloud,
dense model coordinates with a rigid fit for the non-symmetric objects, bfloat16
products where the CPU has AMX-BF16 units, batches of one object type, 128 points, and 60
ICP iterations on 2,000 model points after the refinement at test time.
Result on a 2-core CPU (AMD EPYC, no AMX-BF16, so float32 products; fresh clone and
virtual environment, ``python -m pip install . && python train.py``, 2026-12-22): 2,608 steps
in 17.0 min of training (the time limit), 1.1 min of evaluation, **77.4 % mean ADD(-S) < 0.1
d** after 2 refinement iterations and ICP on the held-out scenes (symmetric objects 97.5 %,
non-symmetric 67.3 %, their median rotation error 5.9 degrees, translation 0.39 cm); 56.6 %
without ICP; 22.8 min for the whole command (install, 612 frames rendered, training,
evaluation). The measurements that chose this recipe are in docs/learning.md.
"""

from ctxpose_jax.config import DataConfig, EvalConfig, OptimConfig, TrainConfig
from ctxpose_jax.data.input_pipeline import PipelineConfig
from ctxpose_jax.models import ModelConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        data=DataConfig(kind="synthetic", objects="builtin", root="data/synth"),
        model=ModelConfig(
            num_objects=0,  # from the dataset
            encoder="light",
            mode="context-aware",
            centre_points=True,
            dense_coordinates=True,
            compute_dtype="auto",
        ),
        pipeline=PipelineConfig(crop_size=64, num_points=128, num_model_points=128, augment=True),
        optim=OptimConfig(
            steps=3400,
            batch_size=8,
            batches_by_type=True,
            learning_rate=1e-3,
            lr_schedule="cosine",
            decay_margin=0.016,
            refine_margin=0.013,
            refine_start_fraction=0.8,
        ),
        eval=EvalConfig(every=200, test_icp_iterations=60, test_model_points=2000),
        checkpoint_every=200,
        max_train_minutes=17.0,
    )
