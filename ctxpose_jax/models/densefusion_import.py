"""Parameters of our models from the reference DenseFusion's weights.

The reference's ``PoseNet`` and ``PoseRefineNet`` state dicts (parameter names and
PyTorch layouts: ``Conv2d`` ``(out, in, kh, kw)``, ``Conv1d`` ``(out, in, 1)``,
``Linear`` ``(out, in)``, ``PReLU`` ``(1,)``) map one to one onto the
``densefusion``-mode model with the PSPNet encoder. For the ``context-aware``
mode both heads (and both refiners) start from the reference's; the two extra
layers of the non-symmetric ones start as the identity, so the converted model
computes exactly what the reference does until it is trained further.

The reference's code normalises images without dividing by 255; models
imported from it expect that normalisation (``reference_normalisation`` in the
data pipeline).
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import jax
import numpy as np
from flax import traverse_util

from ctxpose_jax.lib3d.geometry import ROTATION
from ctxpose_jax.models import heads
from ctxpose_jax.models.pose_model import ModelConfig, PoseBatch, pose_model

__all__ = ["DenseFusionImportError", "num_objects_of", "from_densefusion"]


class DenseFusionImportError(ValueError):
    """A state dict lacks a parameter, has an unexpected one, or a wrong shape."""


def _conv2d(w):
    return np.transpose(w, (2, 3, 1, 0))


def _conv1d(w):
    return np.transpose(w[:, :, 0])


def _linear(w):
    return np.transpose(w)


def _identity(w):
    return w


def _prelu(w):
    return np.asarray(w).reshape(())


_ENCODER = "cnn.model.module."
_ESTIMATOR_RULES = [
    (r"feats\.conv1\.weight", lambda m: "encoder/backbone/conv1/kernel", _conv2d),
    (
        r"feats\.layer(\d)\.(\d)\.conv(\d)\.weight",
        lambda m: f"encoder/backbone/layer{m[1]}_{m[2]}/conv{m[3]}/kernel",
        _conv2d,
    ),
    (
        r"feats\.layer(\d)\.0\.downsample\.0\.weight",
        lambda m: f"encoder/backbone/layer{m[1]}_0/downsample/kernel",
        _conv2d,
    ),
    (r"psp\.stages\.(\d)\.1\.weight", lambda m: f"encoder/psp/stage{m[1]}/kernel", _conv2d),
    (r"psp\.bottleneck\.weight", lambda m: "encoder/psp/bottleneck/kernel", _conv2d),
    (r"psp\.bottleneck\.bias", lambda m: "encoder/psp/bottleneck/bias", _identity),
    (r"up_(\d)\.conv\.1\.weight", lambda m: f"encoder/up{m[1]}/conv/kernel", _conv2d),
    (r"up_(\d)\.conv\.1\.bias", lambda m: f"encoder/up{m[1]}/conv/bias", _identity),
    (r"up_(\d)\.conv\.2\.weight", lambda m: f"encoder/up{m[1]}/prelu/slope", _prelu),
    (r"final\.0\.weight", lambda m: "encoder/final/kernel", _conv2d),
    (r"final\.0\.bias", lambda m: "encoder/final/bias", _identity),
]
_UNUSED = re.compile(r"cnn\.model\.module\.classifier\..*")  # never called by the reference
_FEAT = {
    "conv1": "levels/geometry/conv1",
    "conv2": "levels/geometry/conv2",
    "e_conv1": "levels/e_conv1",
    "e_conv2": "levels/e_conv2",
    "conv5": "conv5",
    "conv6": "conv6",
}
_LEAF = {"weight": "kernel", "bias": "bias"}


def _map_fusion_key(key: str, prefix: str):
    """``feat.*`` (PoseNetFeat / PoseRefineNetFeat, Conv1d) -> our fusion module under ``prefix``."""
    m = re.fullmatch(r"feat\.(\w+)\.(weight|bias)", key)
    if m and m[1] in _FEAT:
        return f"{prefix}/{_FEAT[m[1]]}/{_LEAF[m[2]]}", _conv1d if m[2] == "weight" else _identity
    return None


def _map_estimator_key(key: str):
    if key.startswith(_ENCODER):
        rest = key[len(_ENCODER) :]
        for pattern, path, convert in _ESTIMATOR_RULES:
            m = re.fullmatch(pattern, rest)
            if m:
                return f"trunk/params/{path(m)}", convert
        return None
    fusion = _map_fusion_key(key, "trunk/params/fusion")
    if fusion:
        return fusion
    m = re.fullmatch(r"conv(\d)_([rtc])\.(weight|bias)", key)
    if m:
        layer = f"{m[2]}_out" if m[1] == "4" else f"{m[2]}_hidden{int(m[1]) - 1}"
        return f"heads/shared/params/{layer}/{_LEAF[m[3]]}", _conv1d if m[3] == "weight" else _identity
    return None


def _map_refiner_key(key: str):
    fusion = _map_fusion_key(key, "refiners/shared/params/fusion")
    if fusion:
        return fusion
    m = re.fullmatch(r"conv(\d)_([rt])\.(weight|bias)", key)
    if m:
        layer = f"{m[2]}_out" if m[1] == "3" else f"{m[2]}_hidden{int(m[1]) - 1}"
        return f"refiners/shared/params/head/{layer}/{_LEAF[m[3]]}", _linear if m[3] == "weight" else _identity
    return None


def num_objects_of(estimator_state: Mapping) -> int:
    """Number of objects of a reference ``PoseNet`` state dict (from ``conv4_r``)."""
    if "conv4_r.weight" not in estimator_state:
        raise DenseFusionImportError("estimator state dict has no 'conv4_r.weight' (is it a PoseNet state dict?)")
    return int(np.shape(estimator_state["conv4_r.weight"])[0]) // ROTATION.size


def _convert(state: Mapping, mapper, flat_template: dict, what: str) -> dict:
    out = {}
    for key, value in state.items():
        if what == "estimator" and _UNUSED.fullmatch(key):
            continue
        mapped = mapper(key)
        if mapped is None:
            raise DenseFusionImportError(f"{what} state dict: unexpected parameter '{key}'")
        path, convert = mapped
        array = np.asarray(convert(np.asarray(value, dtype=np.float32)), dtype=np.float32)
        expected = flat_template.get(path)
        if expected is None or expected.shape != array.shape:
            raise DenseFusionImportError(
                f"{what} state dict: '{key}' has shape {np.shape(value)}, which does not fit {path} "
                f"{None if expected is None else expected.shape}"
            )
        out[path] = array
    prefixes = ("refiners/",) if what == "refiner" else ("trunk/", "heads/")
    missing = sorted(p for p in flat_template if p.startswith(prefixes) and p not in out)
    if missing:
        raise DenseFusionImportError(
            f"{what} state dict lacks parameters for {missing[:5]}{' ...' if len(missing) > 5 else ''}"
        )
    return out


def _deepen(variables: dict, branches: str, first_extra: int) -> dict:
    """Copies a DenseFusion head's variables into a deeper head whose extra layers
    are identities."""
    head = dict(variables["params"])
    for b in branches:
        for k, width in enumerate(heads.EXTRA_LAYERS):
            head[f"{b}_hidden{first_extra + k}"] = {
                "kernel": np.eye(width, dtype=np.float32),
                "bias": np.zeros(width, np.float32),
            }
    return {"params": head}


def from_densefusion(
    estimator_state: Mapping,
    refiner_state: Mapping,
    mode: str = "densefusion",
    image_hw: tuple[int, int] = (120, 120),
    num_points: int = 500,
):
    """Our parameters from reference state dicts (name -> array, PyTorch layout).

    Returns ``(config, params)`` for :func:`ctxpose_jax.models.pose_model`, with the
    PSPNet encoder and the given ``mode``. Every parameter must be present with the
    reference's shape (the unused ``classifier`` is dropped); anything else raises
    :class:`DenseFusionImportError` naming it.
    """
    if mode not in ("densefusion", "context-aware"):
        raise ValueError(f"mode must be 'densefusion' or 'context-aware', got {mode!r}")
    num_objects = num_objects_of(estimator_state)
    df_config = ModelConfig(num_objects, "pspnet", "densefusion")
    batch = PoseBatch(
        np.zeros((1, *image_hw, 3), np.float32),
        np.zeros((1, num_points, 3), np.float32),
        np.zeros((1, num_points), np.int32),
        np.zeros((1,), np.int32),
        np.zeros((1,), bool),
    )
    template = jax.eval_shape(lambda: pose_model(df_config).init(jax.random.key(0), batch))
    flat_template = traverse_util.flatten_dict(template, sep="/")
    flat = _convert(estimator_state, _map_estimator_key, flat_template, "estimator")
    flat.update(_convert(refiner_state, _map_refiner_key, flat_template, "refiner"))
    params = traverse_util.unflatten_dict(flat, sep="/")
    if mode == "densefusion":
        return df_config, params
    head, refiner = params["heads"]["shared"], params["refiners"]["shared"]
    params["heads"] = {"symmetric": head, "nonsymmetric": _deepen(head, "rtc", len(heads.ESTIMATOR_HIDDEN))}
    deep_refiner = {
        "params": dict(
            refiner["params"],
            head=_deepen({"params": refiner["params"]["head"]}, "rt", len(heads.REFINER_HIDDEN))["params"],
        )
    }
    params["refiners"] = {"symmetric": refiner, "nonsymmetric": deep_refiner}
    return ModelConfig(num_objects, "pspnet", "context-aware"), params
