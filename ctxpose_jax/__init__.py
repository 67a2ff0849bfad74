"""ctxpose-jax: context-aware 6D pose estimation of known objects from RGB-D.

Public modules:

* :mod:`ctxpose_jax.geometry` - quaternions, poses, camera projection, nearest
  neighbours.
* :mod:`ctxpose_jax.metrics` - BOP / LineMOD pose-error metrics and accuracies.
* :mod:`ctxpose_jax.losses` - the estimator and refiner training losses.

Conventions: metres, poses map model to camera (``x_cam = R x_model + t``),
quaternions ``(w, x, y, z)``, OpenCV pinhole cameras.
"""

from ctxpose_jax import geometry, losses, metrics

__version__ = "0.1.0"

__all__ = ["geometry", "losses", "metrics"]
