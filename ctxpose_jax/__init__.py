"""ctxpose-jax: context-aware 6D pose estimation of known objects from RGB-D.

The entry points, importable from the package (loaded on first use, so that
``import ctxpose_jax`` stays light):

* :func:`pose_model` and :class:`ModelConfig` - the networks as pure functions
  (:mod:`ctxpose_jax.models`);
* :func:`train_and_evaluate` and :class:`TrainConfig` - training
  (:mod:`ctxpose_jax.training.train_pose`, :mod:`ctxpose_jax.config`);
* :class:`Predictor` - poses of the objects in an RGB-D frame (:mod:`ctxpose_jax.inference.predictor`);
* :class:`BopDataset`, :class:`LinemodDataset` - readers of datasets on disk
  (:mod:`ctxpose_jax.data`).

Building blocks: :mod:`ctxpose_jax.lib3d.geometry` (quaternions, poses, cameras,
nearest neighbours), :mod:`ctxpose_jax.pose.losses` (ADD / ADD-S and the
confidence-weighted objective), :mod:`ctxpose_jax.evaluation.metrics` (BOP / LineMOD
metrics), :mod:`ctxpose_jax.lib3d.icp` (ICP).

Conventions: metres, poses map model to camera (``x_cam = R x_model + t``),
quaternions ``(w, x, y, z)``, OpenCV pinhole cameras.
"""

import importlib

from ctxpose_jax.evaluation import metrics
from ctxpose_jax.lib3d import geometry
from ctxpose_jax.pose import losses

__version__ = "0.1.0"

_ENTRY_POINTS = {
    "pose_model": "ctxpose_jax.models",
    "ModelConfig": "ctxpose_jax.models",
    "train_and_evaluate": "ctxpose_jax.training.train_pose",
    "TrainConfig": "ctxpose_jax.config",
    "Predictor": "ctxpose_jax.inference.predictor",
    "BopDataset": "ctxpose_jax.data.bop",
    "LinemodDataset": "ctxpose_jax.data.linemod",
}

__all__ = ["geometry", "losses", "metrics", *_ENTRY_POINTS]


def __getattr__(name):
    if name in _ENTRY_POINTS:
        return getattr(importlib.import_module(_ENTRY_POINTS[name]), name)
    raise AttributeError(f"module 'ctxpose_jax' has no attribute {name!r}")
