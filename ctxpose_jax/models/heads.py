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

from ctxpose_jax.lib3d.geometry import ROTATION
from ctxpose_jax.models.fusion import FusedDense, FusedFeatures
from ctxpose_jax.models.precision import dense

ESTIMATOR_HIDDEN = (640, 256, 128)
REFINER_HIDDEN = (512, 128)
EXTRA_LAYERS = (128, 128)


def _branch(x, hidden, outputs, name, compute_dtype, out_init=None):
    for i, f in enumerate(hidden):
        # The estimator's first layer takes the fused features, the global one unrepeated.
        layer = FusedDense if isinstance(x, FusedFeatures) else dense
        x = nn.relu(layer(f, compute_dtype, name=f"{name}_hidden{i}")(x))
    # The few outputs per object (quaternion, offset, confidence) keep float32's digits.
    if out_init is None:
        return dense(outputs, name=f"{name}_out")(x)
    return dense(outputs, kernel_init=nn.initializers.zeros, bias_init=out_init, name=f"{name}_out")(x)


def _identity_rotations(key, shape, dtype=jnp.float32):
    """Bias of ``shape (ROTATION.size O,)`` that makes every object's rotation the identity."""
    return jnp.tile(jnp.array(ROTATION.identity, dtype), shape[0] // ROTATION.size)


def _select(out, obj, k):
    """``(..., O * k)`` per-object outputs -> ``(..., k)`` of each sample's object."""
    shaped = out.reshape(out.shape[:-1] + (-1, k))
    index = obj.reshape(obj.shape + (1,) * (shaped.ndim - obj.ndim))
    return jnp.take_along_axis(shaped, index.astype(jnp.int32), axis=-2)[..., 0, :]


class EstimatorHead(nn.Module):
    """``(B, N, F)`` features (an array or :class:`~ctxpose_jax.models.fusion.FusedFeatures`),
    ``(B,)`` object indices -> a dict with the
    requested ``branches`` of: ``"r"`` quaternions ``(B, N, 4)``, ``"t"`` translation
    offsets ``(B, N, 3)``, ``"c"`` confidences ``(B, N)`` and, for models with dense
    coordinates, ``"x"``: each point's predicted model-frame coordinates ``(B, N, 3)``
    (metres).

    Branches are independent: inference evaluates ``"c"`` on every point and ``"rt"``
    only on the most confident one, with the same parameters.
    """

    num_objects: int
    hidden: tuple[int, ...] = ESTIMATOR_HIDDEN
    branches: str = "rtc"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, features, obj):
        out = {}
        for b in self.branches:
            k = _ESTIMATOR_OUTPUTS[b]
            out[b] = _select(_branch(features, self.hidden, k * self.num_objects, b, self.compute_dtype), obj, k)
        if "c" in out:
            out["c"] = jax.nn.sigmoid(out["c"][..., 0])
        return out


_ESTIMATOR_OUTPUTS = {"r": ROTATION.size, "t": 3, "c": 1, "x": 3}


class RefinerHead(nn.Module):
    """``(B, F)`` global feature, ``(B,)`` object indices -> residual quaternion
    ``(B, 4)`` and translation ``(B, 3)`` (a global translation, not an offset).

    Unlike the reference, the output layers start at the identity residual (zero
    kernels, biases of the identity rotation and ``0``): a refiner that has not learnt yet
    leaves the estimate as it is, where a randomly initialised one would scramble
    it (the reference's refiner is known to make poses worse before it has learnt).
    """

    num_objects: int
    hidden: tuple[int, ...] = REFINER_HIDDEN
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, features, obj):
        r = _select(
            _branch(
                features, self.hidden, ROTATION.size * self.num_objects, "r", self.compute_dtype, _identity_rotations
            ),
            obj,
            ROTATION.size,
        )
        t = _select(
            _branch(features, self.hidden, 3 * self.num_objects, "t", self.compute_dtype, nn.initializers.zeros), obj, 3
        )
        return r, t
