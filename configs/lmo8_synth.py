"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

``objects`` may be any BOP models directory (PLY in mm with vertex colours;
``--set objects=PATH``; the default is ``../shared/data/lmo/models``). The data (612
frames) are generated into data/lmo8_synth on the first run and cached. The settings
of ``demo`` before docs/learning.md's recipe (raw cloud, quaternion hypotheses only,
256 points, float32, mixed batches), 2,000 steps of 8 without a time limit: the
benchmark of ``scripts/paper_claim.py`` (``docs/results.md``), kept so that its
numbers reproduce. The new recipe on these objects is
``--set centre_points=True --set dense_coordinates=True --set compute_dtype=auto
--set batches_by_type=True --set num_points=128 --set num_model_points=128``; it has
not been measured on them yet.

Result on the 2-core development machine (sharing the cores with a segmenter
training, so the time is an upper bound): 44.1 min of training, 17.3 % mean ADD(-S)
< 0.1 d after 2 refinement iterations on the held-out scenes (eggbox 65.3 %, glue
72.2 %, the six non-symmetric objects 0-1.2 %).
"""

from configs import demo
from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    return demo.get_config()._replace(
        objects="../shared/data/lmo/models",
        data_dir="data/lmo8_synth",
        steps=2000,
        max_train_minutes=0.0,
        num_points=256,
        num_model_points=256,
        centre_points=False,
        dense_coordinates=False,
        compute_dtype="float32",
        batches_by_type=False,
        refine_start_fraction=0.7,
        eval_every=250,
        checkpoint_every=250,
    )
