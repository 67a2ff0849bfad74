"""The paper's settings on ``lmo8_synth``'s data: the baseline of docs/results.md.

    ctxpose-study --configs lmo8_synth_baseline:densefusion lmo8_synth_baseline lmo8_synth_baseline:symmetry_aware

The settings of ``demo`` before docs/learning.md's recipe (raw cloud, quaternion
hypotheses only, 256 points, float32, mixed batches), 2,000 steps of 8 without a time
limit, no ICP: the first benchmark of ``docs/results.md``, kept so
that its numbers reproduce. Same data as ``lmo8_synth`` (data/lmo8_synth).

Result on a 2-core CPU (sharing the cores with a segmenter
training, so the time is an upper bound): 44.1 min of training, 17.3 % mean ADD(-S)
< 0.1 d after 2 refinement iterations on the held-out scenes (eggbox 65.3 %, glue
72.2 %, the six non-symmetric objects 0-1.2 %).
"""

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import apply_variants, demo, lmo8_synth

#: the paper's comparison, as ``lmo8_synth``'s
VARIANTS = lmo8_synth.VARIANTS


def get_config(variant: str = "") -> TrainConfig:
    config = demo.get_config()
    config = config._replace(
        data=config.data._replace(objects="data/lmo/models", root="data/lmo8_synth"),
        model=config.model._replace(centre_points=False, dense_coordinates=False, compute_dtype="float32"),
        pipeline=config.pipeline._replace(num_points=256, num_model_points=256),
        optim=config.optim._replace(steps=2000, batches_by_type=False, refine_start_fraction=0.7),
        eval=config.eval._replace(every=250, test_icp_iterations=0, test_model_points=0),
        checkpoint_every=250,
        max_train_minutes=0.0,
    )
    return apply_variants(config, variant, VARIANTS, "lmo8_synth_baseline")
