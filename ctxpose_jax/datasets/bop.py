"""Reading the BOP format (https://bop.felk.cvut.cz): models, cameras, GT poses,
and pose-estimation results.

BOP stores millimetres; everything returned here is in **metres** (converted at
this boundary). Poses map model to camera, ``x_cam = R x_model + t``. Any file or
field that is missing or malformed raises :class:`BopFormatError` naming it.
"""

from __future__ import annotations

import csv
import json
import pathlib
from typing import NamedTuple

import numpy as np

from ctxpose_jax import metrics

__all__ = [
    "BopFormatError",
    "ObjectInfo",
    "load_models_info",
    "load_model_points",
    "load_scene_camera",
    "load_scene_gt",
    "Estimate",
    "load_results_csv",
]

MM = 1e-3  # BOP millimetres to library metres


class BopFormatError(ValueError):
    """A BOP file is missing, unreadable or has a malformed field."""


class ObjectInfo(NamedTuple):
    obj_id: int
    diameter: float  #: metres
    symmetric: bool  #: has any discrete or continuous symmetry
    sym_R: np.ndarray  #: (S, 3, 3) symmetry rotations, identity first
    sym_t: np.ndarray  #: (S, 3) symmetry translations, metres


def _read_json(path: pathlib.Path):
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise BopFormatError(f"{path}: cannot read JSON ({err})") from err


def _field(entry: dict, key: str, path: pathlib.Path, where: str, size: int | None = None):
    if key not in entry:
        raise BopFormatError(f"{path}: {where} has no field '{key}'")
    value = entry[key]
    if size is not None:
        value = np.asarray(value, dtype=np.float64)
        if value.size != size or not np.all(np.isfinite(value)):
            raise BopFormatError(f"{path}: {where} field '{key}' must be {size} finite numbers, got {entry[key]!r}")
    return value


def load_models_info(models_dir, max_sym_disc_step: float = 0.01) -> dict[int, ObjectInfo]:
    """``models_info.json`` of a models directory: diameters and symmetries (metres)."""
    path = pathlib.Path(models_dir) / "models_info.json"
    infos = {}
    for key, entry in _read_json(path).items():
        diameter = float(_field(entry, "diameter", path, f"object {key}", size=1)) * MM
        sym_R, sym_t = metrics.symmetry_transformations(entry, max_sym_disc_step, unit_scale=MM)
        symmetric = bool(entry.get("symmetries_discrete") or entry.get("symmetries_continuous"))
        infos[int(key)] = ObjectInfo(int(key), diameter, symmetric, sym_R, sym_t)
    return infos


def load_model_points(models_dir, obj_id: int) -> np.ndarray:
    """Vertices of ``obj_XXXXXX.ply`` in metres, ``(V, 3)`` float64."""
    import trimesh

    path = pathlib.Path(models_dir) / f"obj_{obj_id:06d}.ply"
    if not path.is_file():
        raise BopFormatError(f"{path}: model file not found")
    try:
        mesh = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise BopFormatError(f"{path}: cannot read PLY ({err})") from err
    return np.asarray(mesh.vertices, dtype=np.float64) * MM


def load_scene_camera(scene_dir) -> dict[int, dict]:
    """``scene_camera.json``: per image ``K`` (3, 3) and ``depth_scale`` (mm per unit)."""
    path = pathlib.Path(scene_dir) / "scene_camera.json"
    cameras = {}
    for key, entry in _read_json(path).items():
        K = _field(entry, "cam_K", path, f"image {key}", size=9).reshape(3, 3)
        scale = float(entry.get("depth_scale", 1.0))
        cameras[int(key)] = {"K": K, "depth_scale": scale}
    return cameras


def load_scene_gt(scene_dir) -> dict[int, list[dict]]:
    """``scene_gt.json``: per image a list of ``{obj_id, R (3, 3), t (3,) metres}``."""
    path = pathlib.Path(scene_dir) / "scene_gt.json"
    gt = {}
    for key, entries in _read_json(path).items():
        items = []
        for k, entry in enumerate(entries):
            where = f"image {key} instance {k}"
            items.append({
                "obj_id": int(_field(entry, "obj_id", path, where)),
                "R": _field(entry, "cam_R_m2c", path, where, size=9).reshape(3, 3),
                "t": _field(entry, "cam_t_m2c", path, where, size=3) * MM,
            })
        gt[int(key)] = items
    return gt


class Estimate(NamedTuple):
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  #: (3, 3)
    t: np.ndarray  #: (3,) metres
    time: float  #: seconds, -1 if unknown


def load_results_csv(path) -> list[Estimate]:
    """A BOP results file: ``scene_id,im_id,obj_id,score,R,t,time`` with ``R`` as 9
    and ``t`` as 3 space-separated numbers (mm)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: results file not found")
    estimates = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        required = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
        missing = [c for c in required if c not in (reader.fieldnames or [])]
        if missing:
            raise BopFormatError(f"{path}: missing columns {missing}")
        for line, row in enumerate(reader, start=2):
            try:
                R = np.array(row["R"].split(), dtype=np.float64).reshape(3, 3)
                t = np.array(row["t"].split(), dtype=np.float64).reshape(3) * MM
                estimates.append(Estimate(int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]),
                                          float(row["score"]), R, t, float(row["time"])))
            except ValueError as err:
                raise BopFormatError(f"{path}: line {line}: {err}") from err
    return estimates
