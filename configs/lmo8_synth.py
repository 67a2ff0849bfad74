"""Synthetic scenes of the 8 real LineMOD-Occlusion models (eggbox and glue symmetric).

    python train.py --config lmo8_synth                       # pose networks
    python train.py --config lmo8_synth --stage segmenter     # segmenter, same workdir

``objects`` may be any BOP models directory (PLY in mm with vertex colours;
``--set objects=PATH``; the default is ``../shared/data/lmo/models``). The data (612
frames) are generated into data/lmo8_synth on the first run and cached. The same
settings as ``demo`` otherwise, 2,000 steps of 8 without a time limit: the benchmark
of ``scripts/paper_claim.py`` (``docs/results.md``).

Result on the 2-core development machine (sharing the cores with a segmenter
training, so the time is an upper bound): 44.1 min of training, 17.3 % mean ADD(-S)
< 0.1 d after 2 refinement iterations on the held-out scenes (eggbox 65.3 %, glue
72.2 %, the six non-symmetric objects 0-1.2 %).
"""

from ctxpose_jax.config import TrainConfig

from configs import demo


def get_config() -> TrainConfig:
    return demo.get_config()._replace(
        objects="../shared/data/lmo/models",
        data_dir="data/lmo8_synth",
        steps=2000,
        max_train_minutes=0.0,
        eval_every=250,
        checkpoint_every=250,
    )
