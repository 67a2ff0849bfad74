"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

``objects`` may be any BOP models directory (PLY in mm with vertex colours;
``--set data.objects=PATH``; the default is ``../shared/data/lmo/models``). The data (612
frames: 40 training scenes x 12 views, 3 validation and 8 held-out test scenes) are
generated into data/lmo8_synth on the first run and cached. The demo's recipe
(docs/learning.md: centred cloud, dense model coordinates with a rigid fit, bfloat16
products where the CPU has AMX-BF16 units, batches of one object type, 128 points, ICP
after the refinement) with an hour of training instead of 17 minutes.
``lmo8_synth_baseline`` keeps the paper's settings without the recipe.

Result on a 2-core CPU (Intel Xeon, AMX-BF16; 2026-12-15; a few
short test runs shared the cores for about 3 of the minutes): 9,000 steps in 41.7 min
of training, 0.7 min of evaluation, **68.8 % mean ADD(-S) < 0.1 d** after 2 refinement
iterations and ICP on the held-out scenes (symmetric objects 98.6 %, non-symmetric
58.8 %: ape 30.5, can 75.0, cat 70.2, driller 88.4, duck 38.9, holepuncher 50.0; their
median rotation error 8.6 degrees, translation 0.46 cm); 50.9 % without ICP, and 32.2 %
after 10 refinement iterations (the refiners, trained over the last 20 % of the steps,
drift).
"""

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import demo


def get_config() -> TrainConfig:
    config = demo.get_config()
    return config._replace(
        data=config.data._replace(objects="../shared/data/lmo/models", root="data/lmo8_synth"),
        optim=config.optim._replace(steps=9000),
        eval=config.eval._replace(every=500),
        checkpoint_every=500,
        max_train_minutes=60.0,
    )
