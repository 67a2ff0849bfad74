"""Dense fusion of colour and geometry (DenseFusion's ``PoseNetFeat`` and
``PoseRefineNetFeat``).

The colour embedding gathered at the chosen pixels, ``(B, N, 32)``, goes through
its own per-point layers (32 -> 64 -> 128) beside the geometry encoder's; the two
are concatenated at both levels, a per-point MLP (-> 512 -> 1024) with average
pooling over the points gives a global feature, and:

* the estimator's :class:`DenseFusion` returns per point
  ``[geometry64, colour64, geometry128, colour128, global1024]`` (1408 features);
* the refiner's :class:`GlobalFusion` returns the global feature only (1024).

Average pooling makes the result independent of the point order; the reference
requires exactly ``num_points`` points, here any ``N`` works.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ctxpose_jax.models.geometry_encoder import PointEncoder
from ctxpose_jax.models.layers import dense

GLOBAL_FEATURES = 1024


class _TwoLevelFeatures(nn.Module):
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour):
        if colour.shape[:2] != points.shape[:2]:
            raise ValueError(f"colour features {colour.shape} and points {points.shape} disagree on (B, N)")
        g1, g2 = PointEncoder(self.compute_dtype, name="geometry")(points)
        c1 = nn.relu(dense(64, self.compute_dtype, name="e_conv1")(colour))
        c2 = nn.relu(dense(128, self.compute_dtype, name="e_conv2")(c1))
        return jnp.concatenate([g1, c1], -1), jnp.concatenate([g2, c2], -1)


class DenseFusion(nn.Module):
    """``(B, N, 3)`` points and ``(B, N, 32)`` colour -> ``(B, N, 1408)``."""

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour):
        level1, level2 = _TwoLevelFeatures(self.compute_dtype, name="levels")(points, colour)
        x = nn.relu(dense(512, self.compute_dtype, name="conv5")(level2))
        x = nn.relu(dense(GLOBAL_FEATURES, self.compute_dtype, name="conv6")(x))
        pooled = jnp.broadcast_to(jnp.mean(x, axis=1, keepdims=True), x.shape)
        return jnp.concatenate([level1, level2, pooled], axis=-1)


class GlobalFusion(nn.Module):
    """``(B, N, 3)`` points and ``(B, N, 32)`` colour -> ``(B, 1024)``."""

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour):
        level1, level2 = _TwoLevelFeatures(self.compute_dtype, name="levels")(points, colour)
        x = nn.relu(dense(512, self.compute_dtype, name="conv5")(jnp.concatenate([level1, level2], -1)))
        x = nn.relu(dense(GLOBAL_FEATURES, self.compute_dtype, name="conv6")(x))
        return jnp.mean(x, axis=1)
