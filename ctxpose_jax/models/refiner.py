"""The iterative refiner: cloud in the current estimate's frame + colour ->
residual pose.

Each refiner has its own fusion (global feature only) and head. In
``"context-aware"`` mode there is one refiner per object type, the non-symmetric
one deeper; in ``"densefusion"`` mode one refiner serves every object.
"""

from __future__ import annotations

import flax.linen as nn

from ctxpose_jax.models import fusion, heads
from ctxpose_jax.models.estimator import check_mode, select_by_type


class _Refiner(nn.Module):
    num_objects: int
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, points, colour, obj):
        features = fusion.GlobalFusion(name="fusion")(points, colour)
        return heads.RefinerHead(self.num_objects, self.hidden, name="head")(features, obj)


class PoseRefiner(nn.Module):
    """Inputs: ``points`` ``(B, N, 3)`` - the cloud expressed in the current pose
    estimate's frame, ``(points_cam - t) @ R``; ``colour`` ``(B, N, 32)`` from the
    estimator; ``obj`` ``(B,)``; ``symmetric`` ``(B,)``.

    Returns the residual pose ``(quaternion (B, 4), translation (B, 3))``, which
    composes on the right of the current estimate: ``T <- T @ dT``.
    """

    num_objects: int
    mode: str = "context-aware"

    @nn.compact
    def __call__(self, points, colour, obj, symmetric):
        check_mode(self.mode)
        if self.mode == "densefusion":
            return _Refiner(self.num_objects, heads.REFINER_HIDDEN, name="refiner")(points, colour, obj)
        sym = _Refiner(self.num_objects, heads.REFINER_HIDDEN, name="symmetric_refiner")(points, colour, obj)
        nonsym = _Refiner(self.num_objects, heads.REFINER_HIDDEN + heads.EXTRA_LAYERS,
                          name="nonsymmetric_refiner")(points, colour, obj)
        return select_by_type(symmetric, sym, nonsym)
