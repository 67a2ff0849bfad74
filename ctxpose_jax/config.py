"""Training configuration: one NamedTuple, each field commented. Experiment files
under ``configs/`` return one from ``get_config()``; ``train.py --set FIELD=VALUE``
overrides fields from the command line."""

from __future__ import annotations

import ast
from typing import NamedTuple


class TrainConfig(NamedTuple):
    # --- data ---
    data: str = "synthetic"  # "synthetic" (generated and cached), "bop" or "linemod" (read from data_dir)
    objects: str = "builtin"  # synthetic only: "builtin" or a BOP models directory (e.g. LineMOD's)
    data_dir: str = "data/synth"  # dataset root: where synthetic data is cached, or the user's dataset
    train_split: str = "train"  # split directory (BOP) or list (LineMOD: train / test / eval)
    val_split: str = "val"  # validation split: the curriculum's margins are measured on it
    test_split: str = "test"  # held-out split of the final evaluation
    synth_seed: int = 0  # synthetic only: generator seed (val and test use seed + 1, seed + 2)
    synth_train_scenes: int = 40  # synthetic only: training scenes
    synth_val_scenes: int = 3  # synthetic only: validation scenes
    synth_test_scenes: int = 8  # synthetic only: held-out test scenes
    synth_frames_per_scene: int = 12  # synthetic only: views per scene
    symmetric_ids: tuple | None = None  # objects trained as symmetric (None: those with symmetries in models_info)
    min_visib_fract: float = 0.1  # BOP: leave out instances less visible than this (all splits alike)
    linemod_test_stride: int = 10  # LineMOD: validate on every n-th test frame (the reference: 10)
    # --- model ---
    encoder: str = "light"  # colour encoder: "pspnet" (DenseFusion's) or "light"
    mode: str = "context-aware"  # "context-aware" (the paper) or "densefusion" (one head and refiner)
    crop_size: int = 80  # side of the square colour crop (multiple of 8)
    num_points: int = 500  # observed points per sample
    num_model_points: int = 500  # model points per sample
    reference_normalisation: bool = False  # the reference's image normalisation (for imported weights)
    centre_points: bool = False  # the geometry branch sees the cloud minus its centroid (the reference: raw cloud)
    # per-point model coordinates as an extra head branch and loss; non-symmetric poses from their rigid fit
    dense_coordinates: bool = False
    # "bfloat16": fusion, heads and refiners in mixed precision; "auto": bfloat16 where the CPU has BF16 units
    compute_dtype: str = "float32"
    coordinate_weight: float = 1.0  # weight of the dense coordinate loss next to the confidence-weighted objective
    # --- optimisation ---
    steps: int = 2000  # training steps (estimator and refiner phases together)
    batch_size: int = 8  # samples per step
    # each batch only symmetric or only non-symmetric objects (faster: one head per batch)
    batches_by_type: bool = False
    learning_rate: float = 1e-4  # Adam's step size (the reference: 1e-4 with 8 summed gradients; see steps.py)
    lr_schedule: str = "constant"  # "constant" or "cosine" (decays to 0 over the steps left in each phase)
    lr_decay_rate: float = 0.3  # factor on the learning rate once the decay margin is reached
    w: float = 0.015  # confidence regulariser weight of the objective
    w_decay_rate: float = 0.3  # factor on w once the decay margin is reached
    decay_margin: float = 0.016  # metres: validation distance that triggers the decay
    refine_margin: float = 0.013  # metres: validation distance that starts the refiner
    # start the refiner after this fraction of the steps at the latest (1: margin only)
    refine_start_fraction: float = 1.0
    refine_iterations: int = 2  # refinement iterations while training the refiner
    symmetric_loss: str = "nearest"  # "nearest" (DenseFusion's ADD-S) or "symmetry_aware" (min over symmetries of ADD)
    sym_disc_step: float = 0.05  # discretisation of continuous symmetries for the symmetry-aware loss
    # --- augmentation ---
    augment: bool = True  # colour jitter, translation noise and occlusion on training samples
    translation_noise: float = 0.03  # metres, added to cloud and target
    occlusion_probability: float = 0.3  # chance of cutting a random occluder out of a training mask
    # --- segmentation stage (train.py --stage segmenter) ---
    segmenter_steps: int = 1500  # training steps of the segmenter
    segmenter_batch_size: int = 4  # frames per segmenter step
    segmenter_learning_rate: float = 2e-3  # Adam's step size, cosine-decayed to 0 over the steps
    segmenter_scale: float = 0.4  # the segmenter sees the image downscaled by this factor
    segmenter_object_weight: float = 5.0  # cross-entropy weight of object pixels relative to background ones
    # --- evaluation and bookkeeping ---
    eval_every: int = 250  # steps between validations (curriculum, best checkpoint)
    checkpoint_every: int = 250  # steps between checkpoints of the latest state
    test_iterations: tuple = (0, 2, 10)  # refinement iterations reported on the test split
    test_icp_iterations: int = 0  # test split: ICP iterations after refine_iterations refinements (0: no ICP column)
    test_model_points: int = 0  # test split: model points per sample for ICP and scoring (0: num_model_points)
    on_nonfinite: str = "stop"  # non-finite loss or gradients: "stop" the run or "skip" the batch (counted)
    seed: int = 0  # parameters, dropout and data order
    loader_workers: int = 2  # threads preparing batches ahead of the step
    max_train_minutes: float = 0.0  # stop training after this long (0: no limit); evaluation still runs
    progress: bool = True  # progress bar


def parse_override(config: TrainConfig, assignment: str) -> TrainConfig:
    """``config`` with ``FIELD=VALUE`` applied; the value is parsed as a Python literal
    (strings may be bare)."""
    if "=" not in assignment:
        raise ValueError(f"override must be FIELD=VALUE, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    if key not in TrainConfig._fields:
        raise ValueError(f"unknown config field {key!r}; fields: {', '.join(TrainConfig._fields)}")
    current = getattr(config, key)
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ValueError(f"{key} must be True or False, got {raw!r}")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if current is not None and not isinstance(value, type(current)) and not (current is None or value is None):
        raise ValueError(f"{key} must be a {type(current).__name__}, got {raw!r}")
    return config._replace(**{key: value})
