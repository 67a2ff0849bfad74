"""The segmenter of ``lmo8_synth_pretrained:background,photometric`` trained on its renders plus
labelled real frames of the scene it is used in: LineMOD-Occlusion scene 2, whose 40 public
RGB frames (``test_rgb``, poses of the 8 objects, masks rendered from them) are read from
``data/lmo`` (link the LM-O dataset there, or ``--set segmenter.real.root=PATH``).

    python train.py --config lmo8_scene2 --stage segmenter               # the released segmenter
    python train.py --config lmo8_scene2:split --stage segmenter         # trained on 20, scored on 19
    python train.py --config lmo8_scene2:split,frames5 --stage segmenter # 5 of those 20

Frame 3 (the RGB-D frame of the LM-O pose test) is never trained on. Without a variant the
segmenter trains on the other 39 frames and scores frame 3; ``split`` trains on the first 20
frames by id (38 to 615) and scores the last 19 (650 to 1,169), a split in time: the
held-out frames show the scene from views the segmenter did not see.

Results (AMD EPYC 2-core, 2026-12-24; means over the 8 objects): ``split`` 60.9 % IoU, 77.9 %
detection, mask AP 32.2 on the 19 held-out frames; the released segmenter (``models/lmo8_scene2``,
23.1 minutes of training) 64.9 % IoU, 83.6 % detection, mask AP 34.9 on the scene's 160 other
BOP test frames. The levers and the frame counts: docs/sim_to_real.md, docs/own_scene.md.

These segmenters know one scene: their LM-O results are not BOP "synthetic-only" results.
"""

from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import apply_variants, lmo8_synth_pretrained

#: the image ids of LM-O scene 2's 40 public RGB frames (``test_rgb/000002``), in time order
FRAMES = (3, 38, 61, 72, 102, 124, 162, 203, 224, 258, 283, 338, 368, 417, 438, 474, 494, 527, 543, 575,
          615, 650, 691, 727, 750, 761, 770, 791, 808, 837, 867, 894, 909, 952, 972, 1012, 1069, 1103, 1144,
          1169)  # fmt: skip
POSE_TEST_FRAME = 3  # the frame whose depth the pose evaluation uses
TRAIN_FIRST = FRAMES[1:21]  # the split in time: the first 20 frames after the pose frame ...
TEST_LAST = FRAMES[21:]  # ... and the last 19


def _split(config: TrainConfig) -> TrainConfig:
    real = config.segmenter.real._replace(train_ids=TRAIN_FIRST, test_ids=TEST_LAST)
    return config._replace(segmenter=config.segmenter._replace(real=real))


def _segmenter(**fields):
    return lambda c: c._replace(segmenter=c.segmenter._replace(**fields))


def _real(**fields):
    return lambda c: c._replace(segmenter=c.segmenter._replace(real=c.segmenter.real._replace(**fields)))


def _network(**fields):
    return lambda c: c._replace(
        segmenter=c.segmenter._replace(network=c.segmenter.network._replace(**fields))
    )  # fmt: skip


#: lever -> the change it makes (comma-separated after the name, applied in order)
VARIANTS = {
    "split": _split,  # train on the first 20 frames, score the last 19
    "frames5": _real(count=5),  # of the training frames, only 5 (evenly spaced in time)
    "frames10": _real(count=10),  # ... only 10
    "finetune": _segmenter(finetune_blocks=5),  # the backbone's last 5 blocks learn, at a tenth of the step size
    "lite2": _network(backbone="efficientnet-lite2"),  # the larger pretrained backbone
    "wide": _network(decoder_width=160),  # a wider decoder (96 channels by default)
    "short": _segmenter(steps=1200),  # half the steps
    "share50": _real(share=0.5),  # half of each batch real frames (three quarters by default)
    "paste": _real(paste=0.5),  # half the frames get objects of a real training frame pasted over them
}


def get_config(variant: str = "") -> TrainConfig:
    config = lmo8_synth_pretrained.get_config("background,photometric")
    frames = tuple(f for f in FRAMES if f != POSE_TEST_FRAME)
    real = config.segmenter.real._replace(
        root="data/lmo",  # link LM-O here (its test_rgb split: the 40 public frames)
        splits=("test_rgb",),
        train_ids=frames,
        test_ids=(POSE_TEST_FRAME,),
        share=0.75,  # of each batch's frames, real ones: 60.9 % held-out IoU against 60.3 at 0.5
    )
    # 2,400 steps: 60.3 % held-out IoU against 54.9 after 1,200 (share 0.5)
    config = config._replace(segmenter=config.segmenter._replace(real=real, steps=2400))
    return apply_variants(config, variant, VARIANTS, "lmo8_scene2")
