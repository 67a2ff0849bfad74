"""The iterative refiner: cloud in the current estimate's frame + colour ->
residual pose.

Each refiner has its own fusion (global feature only) and head. In
``"context-aware"`` mode there is one refiner per object type, the non-symmetric
one deeper; in ``"densefusion"`` mode one refiner serves every object.
"""

from __future__ import annotations

import flax.linen as nn

from ctxpose_jax.models import fusion, heads
from ctxpose_jax.models.estimator import OBJECT_TYPES, check_mode, route_by_type


class Refiner(nn.Module):
    """Inputs: ``points`` ``(B, N, 3)`` - the cloud expressed in the current pose
    estimate's frame, ``(points_cam - t) @ R``; ``colour`` ``(B, N, 32)`` from the
    estimator; ``obj`` ``(B,)``.

    Returns the residual pose ``(quaternion (B, 4), translation (B, 3))``, which
    composes on the right of the current estimate: ``T <- T @ dT``.

    ``__call__`` is :meth:`from_context` of :meth:`colour_context`: the colour's part
    does not change between iterations, so a refinement computes it once.
    """

    num_objects: int
    hidden: tuple[int, ...] = heads.REFINER_HIDDEN
    compute_dtype: str = "float32"

    def setup(self):
        self.fusion = fusion.GlobalFusion(self.compute_dtype)
        self.head = heads.RefinerHead(self.num_objects, self.hidden, self.compute_dtype)

    def colour_context(self, colour):
        """``(B, N, 32)`` colour -> ``(B, N, 512)`` (:meth:`~ctxpose_jax.models.fusion.GlobalFusion.colour_context`)."""
        return self.fusion.colour_context(colour)

    def from_context(self, points, context, obj):
        """The residual pose from the points and a :meth:`colour_context`."""
        return self.head(self.fusion.from_context(points, context), obj)

    def __call__(self, points, colour, obj):
        return self.from_context(points, self.colour_context(colour), obj)


def refiners(num_objects: int, mode: str, compute_dtype: str = "float32") -> dict[str, Refiner]:
    """The refiners of a mode by type name; the non-symmetric one is deeper."""
    check_mode(mode)
    hidden = {
        "symmetric": heads.REFINER_HIDDEN,
        "shared": heads.REFINER_HIDDEN,
        "nonsymmetric": heads.REFINER_HIDDEN + heads.EXTRA_LAYERS,
    }
    return {name: Refiner(num_objects, hidden[name], compute_dtype) for name in OBJECT_TYPES[mode]}


def _by_type(mode, modules, params, method, symmetric, *args):
    call = {name: (lambda *a, name=name: modules[name].apply(params[name], *a, method=method)) for name in modules}
    if mode == "densefusion":
        return call["shared"](*args)
    return route_by_type(symmetric, call["symmetric"], call["nonsymmetric"], *args)


def apply_refiners(mode, modules, params, points, colour, obj, symmetric):
    """Each sample's residual pose from its type's refiner."""
    return _by_type(mode, modules, params, Refiner.__call__, symmetric, points, colour, obj)


def refiner_contexts(mode, modules, params, colour, symmetric):
    """Each sample's :meth:`Refiner.colour_context` from its type's refiner, ``(B, N, 512)``."""
    return _by_type(mode, modules, params, Refiner.colour_context, symmetric, colour)


def apply_refiners_to_context(mode, modules, params, points, context, obj, symmetric):
    """:func:`apply_refiners` with the colour's part given (:func:`refiner_contexts`)."""
    return _by_type(mode, modules, params, Refiner.from_context, symmetric, points, context, obj)
