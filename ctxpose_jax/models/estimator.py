"""The pose estimator: colour encoder -> dense fusion -> per-point pose heads.

Modes:

* ``"context-aware"`` (the paper): one shared encoder and fusion, and two heads,
  DenseFusion's for symmetric objects and a deeper one for non-symmetric objects.
  Every sample of a batch goes through the head of its type.
* ``"densefusion"``: one head for all objects (the baseline).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ctxpose_jax.models import colour_encoder, fusion, heads

MODES = ("context-aware", "densefusion")


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def select_by_type(symmetric, sym_out, nonsym_out):
    """Per sample, the symmetric or the non-symmetric head's outputs."""
    return tuple(
        jnp.where(symmetric.reshape(symmetric.shape + (1,) * (s.ndim - 1)), s, n)
        for s, n in zip(sym_out, nonsym_out)
    )


class PoseEstimator(nn.Module):
    """Inputs (``B`` samples, ``N`` points, crop ``H x W``):

    * ``image`` ``(B, H, W, 3)`` normalised colour crop;
    * ``points`` ``(B, N, 3)`` observed cloud, camera frame, metres;
    * ``choose`` ``(B, N)`` flat row-major indices of the points' pixels in the crop;
    * ``obj`` ``(B,)`` object indices; ``symmetric`` ``(B,)`` booleans.

    Returns ``(pred_r (B, N, 4), pred_t (B, N, 3), pred_c (B, N), colour (B, N, 32))``:
    per-point quaternions, translation offsets (hypothesis ``i`` translates by
    ``points[i] + pred_t[i]``), confidences and the gathered colour embedding that
    the refiner reuses.
    """

    num_objects: int
    encoder: str = "pspnet"
    mode: str = "context-aware"

    @nn.compact
    def __call__(self, image, points, choose, obj, symmetric, train: bool = False):
        check_mode(self.mode)
        embedding = colour_encoder.ENCODERS[self.encoder](name="encoder")(image, train=train)
        colour = fusion.gather_embedding(embedding, choose)
        features = fusion.DenseFusion(name="fusion")(points, colour)
        if self.mode == "densefusion":
            out = heads.EstimatorHead(self.num_objects, name="head")(features, obj)
        else:
            sym = heads.EstimatorHead(self.num_objects, heads.ESTIMATOR_HIDDEN, name="symmetric_head")(features, obj)
            nonsym = heads.EstimatorHead(self.num_objects, heads.ESTIMATOR_HIDDEN + heads.EXTRA_LAYERS,
                                         name="nonsymmetric_head")(features, obj)
            out = select_by_type(symmetric, sym, nonsym)
        return (*out, colour)
