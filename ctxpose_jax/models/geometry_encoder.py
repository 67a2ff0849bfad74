"""Geometry encoder: the PointNet-like branch that embeds the observed cloud.

Per-point dense layers (PyTorch ``Conv1d`` with kernel 1) lift each 3D point to
64 and then 128 features; the two levels are fused with the colour embedding in
:mod:`ctxpose_jax.models.fusion`. Points are ``(B, N, 3)`` in metres, in the camera
frame (estimator) or in the current pose estimate's frame (refiner).
"""

from __future__ import annotations

import flax.linen as nn


class PointEncoder(nn.Module):
    """``(B, N, 3)`` -> per-point features at two levels, ``(B, N, 64)`` and ``(B, N, 128)``."""

    @nn.compact
    def __call__(self, points):
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {points.shape}")
        level1 = nn.relu(nn.Dense(64, name="conv1")(points))
        level2 = nn.relu(nn.Dense(128, name="conv2")(level1))
        return level1, level2
