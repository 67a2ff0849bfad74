"""The paper's setting on a user's copy of DenseFusion's preprocessed LineMOD.

    python train.py --config linemod --set data.root=/path/to/Linemod_preprocessed

PSPNet-ResNet18 encoder, 500 points, the reference's hyper-parameters
(DenseFusion's ``tools/train.py``): Adam at 1e-4 (our batch-mean
gradient of 8 samples is the equivalent of its 8 summed single-sample gradients,
Adam being scale-invariant), w 0.015, both decayed by 0.3 at a validation
distance of 0.016 m, refiner from 0.013 m with 2 training iterations, 3 cm
translation noise, validation on every 10th test frame. The reference trains for
up to 500 epochs of 20 repeats on a GPU; ``steps`` here is one such epoch of the
13 objects' ~2,400 training frames x 20 / 8 per step. Not run on this machine.
"""

from ctxpose_jax.config import DataConfig, EvalConfig, OptimConfig, TrainConfig
from ctxpose_jax.data.input_pipeline import PipelineConfig
from ctxpose_jax.models import ModelConfig


def get_config() -> TrainConfig:
    return TrainConfig(
        data=DataConfig(
            kind="linemod",
            root="Linemod_preprocessed",
            train_split="train",
            val_split="test",
            test_split="eval",
            symmetric_ids=(10, 11),
        ),
        model=ModelConfig(num_objects=0, encoder="pspnet", mode="context-aware"),
        pipeline=PipelineConfig(
            crop_size=120,
            num_points=500,
            num_model_points=500,
            augment=True,
            occlusion_probability=0.0,
            translation_noise=0.03,
        ),
        optim=OptimConfig(
            steps=6000,
            batch_size=8,
            learning_rate=1e-4,
            confidence_weight=0.015,
            decay_margin=0.016,
            refine_margin=0.013,
            refine_iterations=2,
        ),
        eval=EvalConfig(every=1000, test_iterations=(0, 2, 4)),
        checkpoint_every=1000,
    )
