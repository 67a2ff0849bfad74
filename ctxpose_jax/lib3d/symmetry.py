"""The symmetry transformations of an object model, as the BOP toolkit defines them from
``models_info.json``: the discrete ones listed and the continuous ones sampled.

Lengths are in the unit the caller chooses with ``unit_scale`` (BOP files are mm;
ctxpose-jax uses metres).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["symmetry_transformations"]


def symmetry_transformations(
    model_info: Mapping, max_sym_disc_step: float = 0.01, unit_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Symmetry transformations of an object from its BOP ``models_info`` entry.

    Follows the BOP toolkit's ``get_symmetry_transformations``: the identity, then
    each of ``symmetries_discrete`` (row-major 4x4 matrices); every continuous
    symmetry (``axis``, ``offset``) is sampled with ``ceil(pi / max_sym_disc_step)``
    rotations (the step is relative to the diameter: a surface point moves by at
    most ``max_sym_disc_step * diameter`` between samples), and combined with each
    discrete one. The identity comes first.

    Args:
      model_info: one object's entry of ``models_info.json``.
      max_sym_disc_step: discretisation step of continuous symmetries.
      unit_scale: factor applied to the translations (``0.001`` turns BOP's mm into
        metres).

    Returns:
      ``(sym_R (S, 3, 3), sym_t (S, 3))`` as float64 NumPy arrays.
    """
    disc_R, disc_t = [np.eye(3)], [np.zeros(3)]
    for i, sym in enumerate(model_info.get("symmetries_discrete", [])):
        m = np.asarray(sym, dtype=np.float64)
        if m.size != 16:
            raise ValueError(f"symmetries_discrete[{i}] must have 16 values, got {m.size}")
        m = m.reshape(4, 4)
        disc_R.append(m[:3, :3])
        disc_t.append(m[:3, 3])
    cont_R, cont_t = [], []
    for i, sym in enumerate(model_info.get("symmetries_continuous", [])):
        if "axis" not in sym or "offset" not in sym:
            raise ValueError(f"symmetries_continuous[{i}] needs 'axis' and 'offset', got {sorted(sym)}")
        axis = np.asarray(sym["axis"], dtype=np.float64)
        offset = np.asarray(sym["offset"], dtype=np.float64)
        steps = int(math.ceil(math.pi / max_sym_disc_step))
        angles = 2.0 * math.pi * np.arange(steps) / steps
        for R in _rodrigues(axis, angles):
            cont_R.append(R)
            cont_t.append(offset - R @ offset)
    if not cont_R:
        sym_R, sym_t = np.stack(disc_R), np.stack(disc_t)
    else:
        sym_R = np.stack([Rc @ Rd for Rd in disc_R for Rc in cont_R])
        sym_t = np.stack([Rc @ td + tc for td in disc_t for Rc, tc in zip(cont_R, cont_t, strict=True)])
    return sym_R, sym_t * unit_scale


def _rodrigues(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """``(len(angles), 3, 3)`` float64 rotations about ``axis`` (host-side)."""
    k = axis / np.linalg.norm(axis)
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * skew + (1 - c) * (skew @ skew)
