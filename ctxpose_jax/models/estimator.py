"""The pose estimator: colour encoder -> dense fusion -> per-point pose heads.

Modes:

* ``"context-aware"`` (the paper): one shared trunk (encoder and fusion) and two
  heads, DenseFusion's for symmetric objects and a deeper one for non-symmetric
  objects;
* ``"densefusion"``: one head for all objects (the baseline).

In a batch that mixes object types, :func:`route_by_type` runs each sample
through its own type's network only (``lax.map`` over samples with ``lax.cond``),
so a mixed batch costs what its samples cost, not both networks for everyone.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ctxpose_jax.models import colour_encoder, fusion, heads

MODES = ("context-aware", "densefusion")
#: Network names per mode; "shared" serves every object in densefusion mode.
OBJECT_TYPES = {"context-aware": ("symmetric", "nonsymmetric"), "densefusion": ("shared",)}


def check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def route_by_type(symmetric, sym_fn, nonsym_fn, *args):
    """``sym_fn`` or ``nonsym_fn`` per sample of batched ``args`` (leading axis B).

    Both functions take and return batches. A batch of one type runs through its
    function whole (large matrix products); a mixed batch one sample at a time.
    Differentiable; under an outer ``vmap`` the choices become selects that run
    both functions.
    """

    def one(sample):
        s, rest = sample
        rest = jax.tree.map(lambda x: x[None], rest)
        out = jax.lax.cond(s, sym_fn, nonsym_fn, *rest)
        return jax.tree.map(lambda x: x[0], out)

    def mixed(*batch):
        return jax.lax.map(one, (symmetric, batch))

    branch = jnp.where(jnp.all(symmetric), 0, jnp.where(jnp.any(symmetric), 2, 1))
    return jax.lax.switch(branch, (sym_fn, nonsym_fn, mixed), *args)


class EstimatorTrunk(nn.Module):
    """Shared part of the estimator. Inputs (``B`` samples, ``N`` points, crop ``H x W``):

    * ``image`` ``(B, H, W, 3)`` normalised colour crop;
    * ``points`` ``(B, N, 3)`` observed cloud, camera frame, metres;
    * ``choose`` ``(B, N)`` flat row-major indices of the points' pixels in the crop.

    Returns ``(features, colour (B, N, 32))``: the fused per-point features
    (:class:`~ctxpose_jax.models.fusion.FusedFeatures`, 1408 per point) and the
    colour embedding at the points (which the refiner reuses).

    With ``centre_points``, the geometry branch sees the cloud minus its centroid:
    the object's shape is then the signal, not a few-percent ripple on its
    distance from the camera. Per-point translation offsets are unaffected (an
    offset from a point does not depend on where the origin is).
    """

    encoder: str = "pspnet"
    centre_points: bool = False
    compute_dtype: str = "float32"  #: of the encoder's and the fusion's products

    @nn.compact
    def __call__(self, image, points, choose, train: bool = False):
        if self.encoder not in colour_encoder.ENCODERS:
            raise ValueError(f"encoder must be one of {sorted(colour_encoder.ENCODERS)}, got {self.encoder!r}")
        if choose.ndim != 2 or choose.shape[0] != image.shape[0]:
            raise ValueError(f"choose must be (B, N) with B = {image.shape[0]}, got {choose.shape}")
        encoder = colour_encoder.ENCODERS[self.encoder](compute_dtype=self.compute_dtype, name="encoder")
        colour = encoder(image, train=train, pixels=choose)
        if self.centre_points:
            points = points - jnp.mean(points, axis=-2, keepdims=True)
        return fusion.DenseFusion(self.compute_dtype, name="fusion")(points, colour), colour


def estimator_heads(
    num_objects: int, mode: str, branches: str = "rtc", compute_dtype: str = "float32"
) -> dict[str, heads.EstimatorHead]:
    """The heads of a mode by type name; the non-symmetric one is deeper."""
    check_mode(mode)
    deep = heads.ESTIMATOR_HIDDEN + heads.EXTRA_LAYERS
    hidden = {"symmetric": heads.ESTIMATOR_HIDDEN, "shared": heads.ESTIMATOR_HIDDEN, "nonsymmetric": deep}
    return {
        name: heads.EstimatorHead(num_objects, hidden[name], branches, compute_dtype) for name in OBJECT_TYPES[mode]
    }


def apply_heads(mode, head_modules, head_params, features, obj, symmetric):
    """Each sample's head outputs (a dict of branches), routed by type."""
    call = {name: (lambda f, o, name=name: head_modules[name].apply(head_params[name], f, o)) for name in head_modules}
    if mode == "densefusion":
        return call["shared"](features, obj)
    return route_by_type(symmetric, call["symmetric"], call["nonsymmetric"], features, obj)
