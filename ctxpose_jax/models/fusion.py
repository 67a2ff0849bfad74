"""Dense fusion of colour and geometry (DenseFusion's ``PoseNetFeat`` and
``PoseRefineNetFeat``).

The colour embedding gathered at the chosen pixels, ``(B, N, 32)``, goes through
its own per-point layers (32 -> 64 -> 128) beside the geometry encoder's; the two
are concatenated at both levels, a per-point MLP (-> 512 -> 1024) with average
pooling over the points gives a global feature, and:

* the estimator's :class:`DenseFusion` returns per point
  ``[geometry64, colour64, geometry128, colour128, global1024]`` (1408 features) as
  :class:`FusedFeatures`: the 384 local features per point and the global feature
  once per sample, which the heads' first layers (:class:`FusedDense`) multiply
  separately instead of repeating it at every point (the same function and
  parameters as a dense layer on the 1408 concatenated features, about a quarter of
  its products);
* the refiner's :class:`GlobalFusion` returns the global feature only (1024).

Average pooling makes the result independent of the point order; the reference
requires exactly ``num_points`` points, here any ``N`` works.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.models import layers
from ctxpose_jax.models.geometry_encoder import PointEncoder
from ctxpose_jax.models.layers import dense

GLOBAL_FEATURES = 1024


class FusedFeatures(NamedTuple):
    """The estimator's per-point features, ``[local, global]`` at every point, with the
    global feature kept once per sample."""

    local: jax.Array  #: (B, N, 384) ``[geometry64, colour64, geometry128, colour128]``
    pooled: jax.Array  #: (B, 1024) the global (average-pooled) feature

    @property
    def size(self) -> int:
        """Features per point (1408)."""
        return self.local.shape[-1] + self.pooled.shape[-1]

    def concatenated(self) -> jax.Array:
        """``(B, N, 1408)``, the global feature repeated at every point (DenseFusion's layout)."""
        pooled = jnp.broadcast_to(self.pooled[:, None, :], self.local.shape[:2] + self.pooled.shape[-1:])
        return jnp.concatenate([self.local, pooled], axis=-1)

    def at_points(self, index: jax.Array) -> FusedFeatures:
        """The features of point ``index[b]`` of each sample (``(B,)``), keeping the N axis (1)."""
        local = jnp.take_along_axis(self.local, index.reshape(-1, 1, 1), axis=1)
        return FusedFeatures(local, self.pooled)


class FusedDense(nn.Module):
    """A dense layer on :class:`FusedFeatures`: ``concatenated() @ kernel + bias``
    computed as ``local @ kernel[:L] + pooled @ kernel[L:] + bias``, the second product
    once per sample. Parameters, names and initialisation are ``nn.Dense``'s on the
    1408 concatenated features (checkpoints and imported reference weights fit)."""

    features: int
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: FusedFeatures) -> jax.Array:
        layers.check_compute_dtype(self.compute_dtype)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.size, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        split = x.local.shape[-1]
        product = layers.bfloat16_matmul if self.compute_dtype == "bfloat16" else jnp.matmul
        return product(x.local, kernel[:split]) + product(x.pooled, kernel[split:])[:, None, :] + bias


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
    """``(B, N, 3)`` points and ``(B, N, 32)`` colour -> :class:`FusedFeatures`
    (1408 per point)."""

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour):
        level1, level2 = _TwoLevelFeatures(self.compute_dtype, name="levels")(points, colour)
        x = nn.relu(dense(512, self.compute_dtype, name="conv5")(level2))
        x = nn.relu(dense(GLOBAL_FEATURES, self.compute_dtype, name="conv6")(x))
        return FusedFeatures(jnp.concatenate([level1, level2], axis=-1), jnp.mean(x, axis=1))


class GlobalFusion(nn.Module):
    """``(B, N, 3)`` points and ``(B, N, 32)`` colour -> ``(B, 1024)``."""

    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour):
        level1, level2 = _TwoLevelFeatures(self.compute_dtype, name="levels")(points, colour)
        x = nn.relu(dense(512, self.compute_dtype, name="conv5")(jnp.concatenate([level1, level2], -1)))
        x = nn.relu(dense(GLOBAL_FEATURES, self.compute_dtype, name="conv6")(x))
        return jnp.mean(x, axis=1)
