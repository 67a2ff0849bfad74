"""``lmo8_synth``'s objects in the domain-randomised scenes (docs/sim_to_real.md).

    python train.py --config lmo8_synth_randomised                     # pose networks
    python train.py --config lmo8_synth_randomised --stage segmenter   # segmenter, same workdir

The data of the sim-to-real recipes (randomised appearance, data/lmo8_synth_randomised:
the same scenes, poses and views as ``lmo8_synth``, other colours, lights and camera
effects), the segmenter of the base recipe (group normalisation), and the pose
networks of ``lmo8_synth`` trained for 5,400 steps, so that the whole schedule (cosine
decay, refiner from 80 % of the steps) fits ``lmo8_synth``'s hour on a 2-core CPU without
AMX-BF16 units (its 9,000 steps took 42 minutes with them; at this run's 2.2 estimator steps
per second, 9,000 steps would reach the refiner's start after about 55 minutes and the hour
would cut the schedule near 7,900 steps: an estimate, not run).

Result on a 2-core CPU (AMD EPYC, no AMX-BF16; 2026-12-20; each stage
alone on the machine): pose networks 5,400 steps in 44.4 min, **57.8 % mean ADD(-S) <
0.1 d** after 2 refinement iterations and ICP on the held-out randomised scenes (symmetric
99.3 %, non-symmetric 44.0 %), 35.7 % without ICP; on the real LM-O RGB-D frame 5 of 8
objects within 0.1 d with GT masks (``lmo8_synth``: 6 of 8), 0 of 8 with this segmenter's
masks. Segmenter 32.7 min, held-out IoU 23.9 %, detection 37.6 %; on the 40 real LM-O
frames 16.9 % IoU and 22.7 % detection.
"""

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import lmo8_synth


def get_config() -> TrainConfig:
    config = lmo8_synth.get_config()
    return config._replace(
        data=config.data._replace(
            scene=config.data.scene._replace(appearance="randomised"), root="data/lmo8_synth_randomised"
        ),
        optim=config.optim._replace(steps=5400),
        segmenter=config.segmenter._replace(network=config.segmenter.network._replace(norm="group")),
    )
