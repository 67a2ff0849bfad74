"""Geometry encoder: the PointNet-like branch that embeds the observed cloud.

Per-point dense layers (PyTorch ``Conv1d`` with kernel 1) lift each 3D point to
64 and then 128 features; the two levels are fused with the colour embedding in
:mod:`ctxpose_jax.models.fusion`. Points are ``(B, N, 3)`` in metres, in the camera
frame (estimator) or in the current pose estimate's frame (refiner).
"""

from __future__ import annotations

import flax.linen as nn

from ctxpose_jax.models.precision import dense


class PointEncoder(nn.Module):
    """``(B, N, 3)`` -> per-point features at two levels, ``(B, N, 64)`` and ``(B, N, 128)``."""

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points):
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {points.shape}")
        # 3 inputs are too few for a fast reduced-precision product, and the
        # coordinates need float32's digits: the first layer stays float32.
        level1 = nn.relu(dense(64, name="conv1")(points))
        level2 = nn.relu(dense(128, self.compute_dtype, name="conv2")(level1))
        return level1, level2
