"""``lmo8_synth_randomised`` with half its pictures real photographs and a segmenter on the
ImageNet-pretrained EfficientNet-Lite0 (frozen) under a trained FPN-style decoder.

    python train.py --config lmo8_synth_pretrained --stage segmenter
    python evaluate.py --segmentation --checkpoint workdir/lmo8_synth_pretrained \\
        --dataset PATH/TO/lmo --split test_rgb

The segmenter sees the frames at full resolution (scale 1), trained on random 256 x 320
crops of them so that a step costs a quarter of a whole frame's backbone pass; the test
frames are seen whole. Data: data/lmo8_synth_photos (the scenes of ``lmo8_synth``, the
randomised appearance, half the textures photographs of the ``photos`` extra).
"""

from configs import lmo8_synth_randomised
from ctxpose_jax.config import TrainConfig


def get_config() -> TrainConfig:
    config = lmo8_synth_randomised.get_config()
    return config._replace(
        data=config.data._replace(synth_photographs=0.5, root="data/lmo8_synth_photos"),
        segmenter=config.segmenter._replace(
            backbone="efficientnet-lite0",
            scale=1.0,
            crop=(256, 320),
            zoom=0.3,
            steps=1200,
            learning_rate=1e-3,
            warmup_steps=50,
        ),
    )
