"""``lmo8_synth_randomised`` with half its pictures real photographs and a segmenter on the
ImageNet-pretrained EfficientNet-Lite0 under a trained FPN-style decoder.

    python train.py --config lmo8_synth_pretrained --stage segmenter
    python train.py --config lmo8_synth_pretrained:background,photometric --stage segmenter
    python evaluate.py --segmentation --checkpoint workdir/lmo8_synth_pretrained \\
        --dataset PATH/TO/lmo --split test_rgb

The segmenter sees the frames at full resolution (scale 1), trained on random 256 x 320
crops of them so that a step costs a quarter of a whole frame's backbone pass; the test
frames are seen whole. Data: data/lmo8_synth_photos (the scenes of ``lmo8_synth``, the
randomised appearance, half the textures photographs of the ``photos`` extra).

The variant argument is a comma-separated list of the training levers of
:data:`VARIANTS` (measured in docs/sim_to_real.md); without one the backbone is frozen
and the frames are used as rendered (with the colour jitter).

Results on the 40 real LM-O frames (2-core AMD EPYC, 2026-12-22; real IoU, detection, mask AP):
no variant 32.9 %, 38.0 %, 11.6 (30.9 training minutes); ``background`` 30.7 %, 34.4 %, 10.6;
``background,photometric`` 34.1 %, 40.5 %, 15.3 (26.8 minutes; the segmenter of
``models/lmo8_renders``); ``background,photometric,finetune`` 30.2 %, 41.8 %, 13.8.
"""

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import apply_variants, lmo8_synth_randomised

#: lever -> the segmenter fields it sets
LEVERS = {
    "background": {"photograph_background": 0.8},  # real photographs behind the objects in 80 % of the frames
    "photometric": {"photometric": 0.8},  # the strong photometric chain on 80 % of the frames
    "finetune": {"finetune_blocks": 5},  # the backbone's last five blocks learn at a tenth of the step size
}
VARIANTS = {k: lambda c, fields=v: c._replace(segmenter=c.segmenter._replace(**fields)) for k, v in LEVERS.items()}


def get_config(variant: str = "") -> TrainConfig:
    config = lmo8_synth_randomised.get_config()
    config = config._replace(
        data=config.data._replace(scene=config.data.scene._replace(photographs=0.5), root="data/lmo8_synth_photos"),
        segmenter=config.segmenter._replace(
            network=config.segmenter.network._replace(backbone="efficientnet-lite0", scale=1.0),
            crop=(256, 320),
            zoom=0.3,
            steps=1200,
            learning_rate=1e-3,
            warmup_steps=50,
        ),
    )
    return apply_variants(config, variant, VARIANTS, "lmo8_synth_pretrained")
