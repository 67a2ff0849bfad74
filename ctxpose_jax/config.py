"""Training configuration: a :class:`TrainConfig` of one NamedTuple per part, each
field commented, each part passed whole to what uses it (``config.model`` to
:func:`~ctxpose_jax.models.pose_model`, ``config.pipeline`` to the input
pipeline, ...). Experiment files under ``ctxpose_jax/configs/`` return one from
``get_config()``; ``train.py --set PART.FIELD=VALUE`` overrides fields from the
command line (``--set model.encoder=pspnet``, ``--set optim.steps=500``)."""

from __future__ import annotations

import ast
from typing import NamedTuple

from ctxpose_jax.data.input_pipeline import PipelineConfig
from ctxpose_jax.models import ModelConfig
from ctxpose_jax.segmentation.semantic import SegmenterConfig
from ctxpose_jax.synth.scenes import SceneConfig

__all__ = [
    "DataConfig",
    "OptimConfig",
    "RealFramesConfig",
    "SegmenterTrainConfig",
    "EvalConfig",
    "TrainConfig",
    "parse_override",
    "to_dict",
]


class DataConfig(NamedTuple):
    kind: str = "synthetic"  # "synthetic" (generated and cached), "bop" or "linemod" (read from root)
    objects: str = "builtin"  # synthetic only: "builtin" or a BOP models directory (e.g. LineMOD's)
    root: str = "data/synth"  # dataset root: where synthetic data is cached, or the user's dataset
    train_split: str = "train"  # split directory (BOP) or list (LineMOD: train / test / eval)
    val_split: str = "val"  # validation split: the curriculum's margins are measured on it
    test_split: str = "test"  # held-out split of the final evaluation
    synth_seed: int = 0  # synthetic only: generator seed (val and test are other scenes of it)
    synth_train_scenes: int = 40  # synthetic only: training scenes
    synth_val_scenes: int = 3  # synthetic only: validation scenes
    synth_test_scenes: int = 8  # synthetic only: held-out test scenes
    synth_frames_per_scene: int = 12  # synthetic only: views per scene
    scene: SceneConfig = SceneConfig()  # synthetic only: what the scenes look like (ctxpose_jax.synth.scenes)
    symmetric_ids: tuple | None = None  # objects trained as symmetric (None: those with symmetries in models_info)
    min_visib_fract: float = 0.1  # BOP: leave out instances less visible than this (all splits alike)
    linemod_test_stride: int = 10  # LineMOD: validate on every n-th test frame (the reference: 10)


class OptimConfig(NamedTuple):
    steps: int = 2000  # training steps (estimator and refiner phases together)
    batch_size: int = 8  # samples per step
    # each batch only symmetric or only non-symmetric objects (faster: one head per batch)
    batches_by_type: bool = False
    #: Adam's step size (the reference: 1e-4 with 8 summed gradients; see pose/training_step.py)
    learning_rate: float = 1e-4
    lr_schedule: str = "constant"  # "constant" or "cosine" (decays to 0 over the steps left in each phase)
    lr_decay_rate: float = 0.3  # factor on the learning rate once the decay margin is reached
    confidence_weight: float = 0.015  # the objective's w: confidence regulariser weight of the objective
    confidence_weight_decay_rate: float = 0.3  # factor on confidence_weight once the decay margin is reached
    decay_margin: float = 0.016  # metres: validation distance that triggers the decay
    refine_margin: float = 0.013  # metres: validation distance that starts the refiner
    # start the refiner after this fraction of the steps at the latest (1: margin only)
    refine_start_fraction: float = 1.0
    refine_iterations: int = 2  # refinement iterations while training the refiner
    symmetric_loss: str = "nearest"  # "nearest" (DenseFusion's ADD-S) or "symmetry_aware" (min over symmetries of ADD)
    sym_disc_step: float = 0.05  # discretisation of continuous symmetries for the symmetry-aware loss
    coordinate_weight: float = 1.0  # weight of the dense coordinate loss next to the confidence-weighted objective
    on_nonfinite: str = "stop"  # non-finite loss or gradients: "stop" the run or "skip" the batch (counted)


class RealFramesConfig(NamedTuple):
    """Labelled real frames of the user's scene that the segmenter trains on beside the renders."""

    #: a BOP dataset root (with models/) holding the labelled frames ("": renders only); visible masks from
    #: mask_visib/ where present, otherwise rendered from the models and the GT poses of scene_gt.json
    root: str = ""
    splits: tuple = ("test",)  # its split directories of labelled frames (rgb/, scene_gt.json, scene_camera.json)
    #: image ids trained on, in every scene of the splits (): every image not in test_ids
    train_ids: tuple = ()
    test_ids: tuple = ()  # image ids held out: never trained on, scored after training beside the held-out renders
    count: int = 0  # train on this many of the training images, evenly spaced in id order (0: all of them)
    share: float = 0.5  # fraction of each batch's frames drawn from the real frames (the rest are renders)
    #: probability that a training frame (real or render) gets up to 3 objects of a random training real frame
    #: pasted over it, scaled and moved (augment.paste_instances; 0: none, and no random number is drawn for it)
    paste: float = 0.0


class SegmenterTrainConfig(NamedTuple):
    steps: int = 1500  # training steps of the segmenter (train.py --stage segmenter)
    batch_size: int = 4  # frames per segmenter step
    learning_rate: float = 2e-3  # Adam's step size, cosine-decayed to 0 over the steps
    #: Adam's step size rises linearly from 0 to learning_rate over these first steps, then the cosine decay
    #: runs over the rest (0: no warm-up, the decay from the first step)
    warmup_steps: int = 0
    network: SegmenterConfig = SegmenterConfig(num_objects=0)  # the network (its num_objects set from the data)
    object_weight: float = 5.0  # cross-entropy weight of object pixels relative to background ones
    #: True: the objects' weight shared so that every object class weighs the same in total (rare objects'
    #: pixels more), from the training labels' pixel counts (segmentation.balanced_class_weights)
    balance: bool = False
    #: training frames zoomed by a random factor in [1 / (1 + zoom), 1 + zoom] (log-uniform) about a
    #: random point and shifted, edges reflected (0: the frames as rendered)
    zoom: float = 0.0
    #: (h, w), multiples of 16: train on random crops of this size of the network-size frame, so that a
    #: larger scale costs no more per step (the test frames are seen whole); (): whole frames
    crop: tuple = ()
    #: training frames' photometric jitter (with pipeline.augment): brightness, contrast and saturation
    #: factors drawn in [1 - x, 1 + x] (x < 1) and a hue shift in [-x, x] turns; the pose crops' default
    colour_jitter: tuple = (0.2, 0.2, 0.2, 0.05)
    #: probability that a training frame (with pipeline.augment) is made grey, after the jitter: its luma
    #: in all three channels, so that the objects must be told from clutter of their colours by shape
    #: (0: every frame in colour; no random number is drawn for it)
    greyscale: float = 0.0
    #: probability that a training frame's non-object pixels (label 0) are replaced by a crop of a real
    #: photograph, object edges feathered (augment.photograph_background; needs the photos extra)
    photograph_background: float = 0.0
    #: probability that a training frame (with pipeline.augment) then goes through the strong photometric
    #: chain (augment.photometric: blur, sharpness, contrast, brightness, colour, hue, noise)
    photometric: float = 0.0
    #: the pretrained backbone's last this many blocks learn too (0: frozen; the stem and all 16 blocks of
    #: lite0: 17), at backbone_learning_rate times the decoder's step size
    finetune_blocks: int = 0
    backbone_learning_rate: float = 0.1  # the fine-tuned backbone blocks' step size relative to the decoder's
    real: RealFramesConfig = RealFramesConfig()  # labelled real frames trained on beside the renders
    #: also export the segmenter every this many steps before the last into segmenter_snapshots/step_NNNNNN
    #: (segmenter directories, each scored like the final one by evaluate.py --segmentation): the fit
    #: against the steps within one run's schedule (0: the final segmenter only)
    snapshot_every: int = 0


class EvalConfig(NamedTuple):
    every: int = 250  # steps between validations (curriculum, best checkpoint)
    test_iterations: tuple = (0, 2, 10)  # refinement iterations reported on the test split
    # test split: ICP iterations after optim.refine_iterations refinements (0: no ICP stage)
    test_icp_iterations: int = 0
    test_model_points: int = 0  # test split: model points per sample for ICP and scoring (0: pipeline's)
    #: test split: also the verified pose: of the network's this many distinct poses per object, each also
    #: turned about the model's axes, refined and ICP'd, the one that fits the depth best
    #: (pose/verification.py; 0: no such stage)
    test_hypotheses: int = 0


class TrainConfig(NamedTuple):
    data: DataConfig = DataConfig()  # what to train and test on
    #: the networks; num_objects comes from the dataset, compute_dtype may be "auto"
    #: (bfloat16 where the CPU has BF16 units)
    model: ModelConfig = ModelConfig(num_objects=0, encoder="light")
    #: samples: points, crop, augmentation (``augment`` applies to training samples only)
    pipeline: PipelineConfig = PipelineConfig(augment=True)
    optim: OptimConfig = OptimConfig()  # optimiser and curriculum of the pose networks
    segmenter: SegmenterTrainConfig = SegmenterTrainConfig()  # the segmentation stage
    eval: EvalConfig = EvalConfig()  # validation and the final test evaluation
    checkpoint_every: int = 250  # steps between checkpoints of the latest state
    seed: int = 0  # parameters, dropout and data order
    loader_workers: int = 2  # threads preparing batches ahead of the step
    max_train_minutes: float = 0.0  # stop training after this long (0: no limit); evaluation still runs
    progress: bool = True  # progress bar
    #: also write the metrics as TensorBoard event files to WORKDIR/tensorboard/{pose,segmenter}
    #: (needs tensorboardX: pip install 'ctxpose-jax[tensorboard]')
    tensorboard: bool = False


def _is_part(value) -> bool:
    return isinstance(value, tuple) and hasattr(value, "_fields")


def to_dict(config) -> dict:
    """The nested configuration as plain dicts (for ``config.json``)."""
    return {k: to_dict(v) if _is_part(v) else v for k, v in config._asdict().items()}


def _field_names(config, prefix: str = "") -> list[str]:
    names = []
    for k, v in config._asdict().items():
        names += _field_names(v, f"{prefix}{k}.") if _is_part(v) else [prefix + k]
    return names


def _parse_value(current, key: str, raw: str):
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ValueError(f"{key} must be True or False, got {raw!r}")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if current is not None and value is not None and not isinstance(value, type(current)):
        raise ValueError(f"{key} must be a {type(current).__name__}, got {raw!r}")
    return value


def parse_override(config: TrainConfig, assignment: str) -> TrainConfig:
    """``config`` with ``PART.FIELD=VALUE`` (or a top-level ``FIELD=VALUE``) applied;
    the value is parsed as a Python literal (strings may be bare)."""
    if "=" not in assignment:
        raise ValueError(f"override must be FIELD=VALUE, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    path = key.split(".")
    if key not in _field_names(config):
        similar = [n for n in _field_names(config) if n.split(".")[-1] == path[-1]]
        hint = f"; did you mean {' or '.join(similar)}?" if similar else f"; fields: {', '.join(_field_names(config))}"
        raise ValueError(f"unknown config field {key!r}{hint}")

    def replace(part, names):
        if len(names) == 1:
            return part._replace(**{names[0]: _parse_value(getattr(part, names[0]), key, raw)})
        return part._replace(**{names[0]: replace(getattr(part, names[0]), names[1:])})

    return replace(config, path)
