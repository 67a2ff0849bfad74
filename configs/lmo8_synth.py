"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

``objects`` may be any BOP models directory (PLY in mm with vertex colours;
``--set data.objects=PATH``; the default is ``../shared/data/lmo/models``). The data (612
frames: 40 training scenes x 12 views, 3 validation and 8 held-out test scenes) are
generated into data/lmo8_synth on the first run and cached. The demo's recipe
(docs/learning.md: centred cloud, dense model coordinates with a rigid fit, bfloat16
products where the CPU has BF16 units, batches of one object type, 128 points, ICP
after the refinement) with an hour of training instead of 17 minutes.
``lmo8_synth_baseline`` keeps the paper's settings without the recipe.

Result: see RESULT below (filled in from the measured run).
"""

from configs import demo
from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    config = demo.get_config()
    return config._replace(
        data=config.data._replace(objects="../shared/data/lmo/models", root="data/lmo8_synth"),
        optim=config.optim._replace(steps=9000),
        eval=config.eval._replace(every=500),
        checkpoint_every=500,
        max_train_minutes=60.0,
    )
