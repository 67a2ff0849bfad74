"""Pose heads: per-point estimator heads and the refiner's global heads.

Each head has independent branches for the rotation (quaternion ``(w, x, y, z)``,
unnormalised), the translation and, for the estimator, the confidence; each
branch ends in one output per object and the sample's object index selects its
own (as DenseFusion's ``index_select``).

Context-aware depths (the paper: the non-symmetric estimator is "ResNet18 with 2
additional layers", its refiner "contains additional layers"): the symmetric
head is DenseFusion's, the non-symmetric one inserts two more 128-wide layers
before the output. Inserted at equal width after a ReLU, they can start as the
identity, so a DenseFusion head converts exactly into a deeper one.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

ESTIMATOR_HIDDEN = (640, 256, 128)
REFINER_HIDDEN = (512, 128)
EXTRA_LAYERS = (128, 128)


def _branch(x, hidden, outputs, name):
    for i, f in enumerate(hidden):
        x = nn.relu(nn.Dense(f, name=f"{name}_hidden{i}")(x))
    return nn.Dense(outputs, name=f"{name}_out")(x)


def _select(out, obj, k):
    """``(..., O * k)`` per-object outputs -> ``(..., k)`` of each sample's object."""
    shaped = out.reshape(out.shape[:-1] + (-1, k))
    index = obj.reshape(obj.shape + (1,) * (shaped.ndim - obj.ndim))
    return jnp.take_along_axis(shaped, index.astype(jnp.int32), axis=-2)[..., 0, :]


class EstimatorHead(nn.Module):
    """``(B, N, F)`` fused features, ``(B,)`` object indices -> per point
    quaternion ``(B, N, 4)``, translation offset ``(B, N, 3)``, confidence ``(B, N)``."""

    num_objects: int
    hidden: tuple[int, ...] = ESTIMATOR_HIDDEN

    @nn.compact
    def __call__(self, features, obj):
        r = _select(_branch(features, self.hidden, 4 * self.num_objects, "r"), obj, 4)
        t = _select(_branch(features, self.hidden, 3 * self.num_objects, "t"), obj, 3)
        c = _select(_branch(features, self.hidden, self.num_objects, "c"), obj, 1)[..., 0]
        return r, t, jax.nn.sigmoid(c)


class RefinerHead(nn.Module):
    """``(B, F)`` global feature, ``(B,)`` object indices -> residual quaternion
    ``(B, 4)`` and translation ``(B, 3)`` (a global translation, not an offset)."""

    num_objects: int
    hidden: tuple[int, ...] = REFINER_HIDDEN

    @nn.compact
    def __call__(self, features, obj):
        r = _select(_branch(features, self.hidden, 4 * self.num_objects, "r"), obj, 4)
        t = _select(_branch(features, self.hidden, 3 * self.num_objects, "t"), obj, 3)
        return r, t
