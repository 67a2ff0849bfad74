"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

``objects`` may be any BOP models directory (PLY in mm with vertex colours;
``--set data.objects=PATH``; the default is ``../shared/data/lmo/models``). The data (612
frames) are generated into data/lmo8_synth on the first run and cached. The settings
of ``demo`` before docs/learning.md's recipe (raw cloud, quaternion hypotheses only,
256 points, float32, mixed batches), 2,000 steps of 8 without a time limit: the
benchmark of ``scripts/paper_claim.py`` (``docs/results.md``), kept so that its
numbers reproduce. The new recipe on these objects is
``--set model.centre_points=True --set model.dense_coordinates=True --set
model.compute_dtype=auto --set optim.batches_by_type=True --set pipeline.num_points=128
--set pipeline.num_model_points=128`` (and ``--set eval.test_icp_iterations=60 --set
eval.test_model_points=2000`` for the ICP stage); it has
not been measured on them yet.

Result on the 2-core development machine (sharing the cores with a segmenter
training, so the time is an upper bound): 44.1 min of training, 17.3 % mean ADD(-S)
< 0.1 d after 2 refinement iterations on the held-out scenes (eggbox 65.3 %, glue
72.2 %, the six non-symmetric objects 0-1.2 %).
"""

from configs import demo
from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    config = demo.get_config()
    return config._replace(
        data=config.data._replace(objects="../shared/data/lmo/models", root="data/lmo8_synth"),
        model=config.model._replace(centre_points=False, dense_coordinates=False, compute_dtype="float32"),
        pipeline=config.pipeline._replace(num_points=256, num_model_points=256),
        optim=config.optim._replace(steps=2000, batches_by_type=False, refine_start_fraction=0.7),
        eval=config.eval._replace(every=250, test_icp_iterations=0, test_model_points=0),
        checkpoint_every=250,
        max_train_minutes=0.0,
    )
