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
* the refiner's :class:`GlobalFusion` returns the global feature only (1024), its
  colour half computed once per refinement (:meth:`GlobalFusion.colour_context`).

Average pooling makes the result independent of the point order; the reference
requires exactly ``num_points`` points, here any ``N`` works.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.models import precision
from ctxpose_jax.models.geometry_encoder import PointEncoder
from ctxpose_jax.models.precision import dense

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
        """The features of points ``index[b]`` of each sample: ``index`` ``(B,)`` keeps the N
        axis (1), ``(B, C)`` gives C points a sample."""
        local = jnp.take_along_axis(self.local, index.reshape(index.shape[0], -1, 1), axis=1)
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
        precision.check_compute_dtype(self.compute_dtype)
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.size, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        split, dtype = x.local.shape[-1], self.compute_dtype
        local = precision.dense_product(x.local, kernel[:split], dtype)
        return local + precision.dense_product(x.pooled, kernel[split:], dtype)[:, None, :] + bias


def _check_per_point(what: str, features: jax.Array, points: jax.Array) -> None:
    if features.shape[:2] != points.shape[:2]:
        raise ValueError(f"{what} {features.shape} and points {points.shape} disagree on (B, N)")


class _TwoLevelFeatures(nn.Module):
    compute_dtype: str = "float32"

    def setup(self):
        self.geometry = PointEncoder(self.compute_dtype)
        self.e_conv1 = dense(64, self.compute_dtype)
        self.e_conv2 = dense(128, self.compute_dtype)

    def colour_levels(self, colour):
        """``(B, N, 32)`` -> the colour features at both levels, ``(B, N, 64)`` and ``(B, N, 128)``."""
        c1 = nn.relu(self.e_conv1(colour))
        return c1, nn.relu(self.e_conv2(c1))

    def __call__(self, points, colour):
        _check_per_point("colour features", colour, points)
        g1, g2 = self.geometry(points)
        c1, c2 = self.colour_levels(colour)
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


class RowBlockDense(nn.Module):
    """A dense layer whose input arrives in blocks of features:
    ``concatenate(blocks) @ kernel + bias`` as the sum of each block's product with its
    rows of the kernel (:meth:`rows`), so that a block that does not change between
    calls is multiplied once. Parameters, names and initialisation are ``nn.Dense``'s on
    ``in_features`` inputs."""

    features: int
    in_features: int
    compute_dtype: str = "float32"

    def setup(self):
        self.kernel = self.param("kernel", nn.initializers.lecun_normal(), (self.in_features, self.features))
        self.bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))

    def rows(self, block: jax.Array, start: int) -> jax.Array:
        """``block @ kernel[start : start + F]`` for a block ``(..., F)`` of the input's
        features ``start ... start + F - 1`` (no bias)."""
        if not 0 <= start <= self.in_features - block.shape[-1]:
            raise ValueError(f"features {start}..{start + block.shape[-1]} exceed the layer's {self.in_features}")
        return precision.dense_product(block, self.kernel[start : start + block.shape[-1]], self.compute_dtype)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.rows(x, 0) + self.bias


class GlobalFusion(nn.Module):
    """``(B, N, 3)`` points and ``(B, N, 32)`` colour -> ``(B, 1024)``.

    The colour's half of the per-point layers (``e_conv1``, ``e_conv2`` and their rows
    of ``conv5``) does not depend on the points, which the refiner moves at every
    iteration: :meth:`colour_context` computes it, ``(B, N, 512)``, once per
    refinement and :meth:`from_context` the rest at each iteration (about a seventh of
    the per-point products fewer; the same function and parameters as ``__call__``).
    """

    compute_dtype: str = "float32"

    def setup(self):
        self.levels = _TwoLevelFeatures(self.compute_dtype)
        self.conv5 = RowBlockDense(512, 384, self.compute_dtype)
        self.conv6 = dense(GLOBAL_FEATURES, self.compute_dtype)

    def colour_context(self, colour):
        """``(B, N, 32)`` -> ``(B, N, 512)``: the colour rows' share of ``conv5``, its bias included."""
        c1, c2 = self.levels.colour_levels(colour)
        return self.conv5.rows(c1, 64) + self.conv5.rows(c2, 256) + self.conv5.bias

    def from_context(self, points, context):
        """``(B, N, 3)`` points and the :meth:`colour_context` ``(B, N, 512)`` -> ``(B, 1024)``."""
        _check_per_point("colour context", context, points)
        g1, g2 = self.levels.geometry(points)
        x = nn.relu(self.conv5.rows(g1, 0) + self.conv5.rows(g2, 128) + context)
        x = nn.relu(self.conv6(x))
        return jnp.mean(x, axis=1)

    def __call__(self, points, colour):
        _check_per_point("colour features", colour, points)
        return self.from_context(points, self.colour_context(colour))
