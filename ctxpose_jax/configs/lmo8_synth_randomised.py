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

Result (AMD EPYC, 2 cores, no AMX-BF16; the record ``docs/records/lmo8_renders_pose_randomised.json``):
the pose networks of ``models/lmo8_renders``, 5,400 steps in 36.4 min of training (2026-12-22,
alone on the machine); on the 438 held-out randomised instances (``evaluate.py --masks gt``,
2026-12-24) **60.7 % ADD(-S) < 0.1 d verified** (the best of 8 hypotheses by the fit to the
depth), 57.1 % for the single pose. This config's own segmenter (from scratch, group
normalisation; ``docs/records/scratch_segmenter_real.json``): 32.2 min of training, on the 40
real LM-O frames 16.9 % IoU and 22.7 % detection.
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
