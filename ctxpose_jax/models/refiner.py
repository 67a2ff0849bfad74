"""The iterative refiner: cloud in the current estimate's frame + colour ->
residual pose.

Each refiner has its own fusion (global feature only) and head. In
``"context-aware"`` mode there is one refiner per object type, the non-symmetric
one deeper; in ``"densefusion"`` mode one refiner serves every object.
"""

from __future__ import annotations

import flax.linen as nn

from ctxpose_jax.models import fusion, heads
from ctxpose_jax.models.estimator import TYPES, check_mode, route_by_type


class Refiner(nn.Module):
    """Inputs: ``points`` ``(B, N, 3)`` - the cloud expressed in the current pose
    estimate's frame, ``(points_cam - t) @ R``; ``colour`` ``(B, N, 32)`` from the
    estimator; ``obj`` ``(B,)``.

    Returns the residual pose ``(quaternion (B, 4), translation (B, 3))``, which
    composes on the right of the current estimate: ``T <- T @ dT``.
    """

    num_objects: int
    hidden: tuple[int, ...] = heads.REFINER_HIDDEN
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, points, colour, obj):
        features = fusion.GlobalFusion(self.compute_dtype, name="fusion")(points, colour)
        return heads.RefinerHead(self.num_objects, self.hidden, self.compute_dtype, name="head")(features, obj)


def refiners(num_objects: int, mode: str, compute_dtype: str = "float32") -> dict[str, Refiner]:
    """The refiners of a mode by type name; the non-symmetric one is deeper."""
    check_mode(mode)
    hidden = {
        "symmetric": heads.REFINER_HIDDEN,
        "shared": heads.REFINER_HIDDEN,
        "nonsymmetric": heads.REFINER_HIDDEN + heads.EXTRA_LAYERS,
    }
    return {name: Refiner(num_objects, hidden[name], compute_dtype) for name in TYPES[mode]}


def apply_refiners(mode, modules, params, points, colour, obj, symmetric):
    """Each sample's residual pose from its type's refiner."""
    call = {name: (lambda p, c, o, name=name: modules[name].apply(params[name], p, c, o)) for name in modules}
    if mode == "densefusion":
        return call["shared"](points, colour, obj)
    return route_by_type(symmetric, call["symmetric"], call["nonsymmetric"], points, colour, obj)
