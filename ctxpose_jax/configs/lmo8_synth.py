"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

The objects are LineMOD's models, read from ``data/lmo/models`` (put or link the
``models`` directory of the BOP LM-O dataset there) or from any BOP models directory (PLY in
mm with vertex colours) given with ``--set data.objects=PATH``. The data (612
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
from ctxpose_jax.configs import apply_variants, demo

#: the paper's comparison on the same data and budget: ``lmo8_synth`` itself is the context-aware
#: networks (separate, deeper non-symmetric heads and refiners)
VARIANTS = {
    # one estimator head and one refiner for all objects: DenseFusion
    "densefusion": lambda c: c._replace(model=c.model._replace(mode="densefusion")),
    # the symmetric objects' loss the minimum over their symmetries of ADD instead of ADD-S
    "symmetry_aware": lambda c: c._replace(optim=c.optim._replace(symmetric_loss="symmetry_aware")),
}


def get_config(variant: str = "") -> TrainConfig:
    config = demo.get_config()
    config = config._replace(
        data=config.data._replace(objects="data/lmo/models", root="data/lmo8_synth"),
        optim=config.optim._replace(steps=9000),
        eval=config.eval._replace(every=500),
        checkpoint_every=500,
        max_train_minutes=60.0,
    )
    return apply_variants(config, variant, VARIANTS, "lmo8_synth")
