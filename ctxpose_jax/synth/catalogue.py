"""Object catalogues: the built-in procedural objects, or any BOP models directory.

Every object is a :class:`CatalogueObject`: a triangle mesh in **metres** with
per-vertex colours, its BOP ``models_info`` entry (in BOP's millimetres) and its
stable resting poses on a plane.

The built-in catalogue has 9 objects of LineMOD-like sizes (diameters 11 to 25 cm),
generated deterministically by code: 3 symmetric ones (a can with a continuous
symmetry, an egg-box-like tray with a 2-fold one, a bottle with a continuous
one) whose colours share the symmetry, and 6 non-symmetric ones of clearly
different shapes whose colours vary over the surface, so that the colour image
tells the pose.
"""

from __future__ import annotations

import colorsys
import json
import pathlib
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import trimesh

from ctxpose_jax.data import bop

__all__ = ["CatalogueObject", "builtin_catalogue", "load_bop_catalogue", "load_catalogue", "write_bop_models"]

_MAX_EDGE = 0.008  # metres: vertex spacing that carries the colour patterns


class CatalogueObject(NamedTuple):
    obj_id: int
    name: str
    mesh: trimesh.Trimesh  #: metres, model frame, with vertex colours (uint8 RGBA)
    info: dict  #: BOP models_info entry (millimetres)
    rest_poses: np.ndarray  #: (P, 4, 4) model-to-plane transforms, object resting on z = 0
    rest_probabilities: np.ndarray  #: (P,) how often each rest pose occurs


def _hsv(h, s, v):
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _part(mesh: trimesh.Trimesh, colour_fn: Callable[[np.ndarray], np.ndarray]) -> trimesh.Trimesh:
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, _MAX_EDGE)
    part = trimesh.Trimesh(v, f, process=True)
    rgb = np.clip(colour_fn(part.vertices), 0.0, 1.0)
    part.visual.vertex_colors = np.concatenate([(255 * rgb).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], 1)
    return part


def _stripes(base, axis_values, period, depth=0.35):
    return base[None] * (1 - depth + depth * (0.5 + 0.5 * np.sin(2 * np.pi * axis_values / period)))[:, None]


def _gradient(p, hue0, hue1, extent):
    """A hue ramp across the x-y-z diagonal: distinguishes every side of the object."""
    u = np.clip((p @ np.array([0.6, 0.5, 0.62]) / extent) * 0.5 + 0.5, 0, 1)
    return np.stack([_hsv(hue0 + (hue1 - hue0) * x, 0.75, 0.9) for x in u])


def _translate(mesh, xyz):
    return mesh.apply_translation(xyz)


def _can():
    body = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48)
    colour = lambda p: np.where(
        (np.abs(p[:, 2]) > 0.045)[:, None], _hsv(0.0, 0.0, 0.75)[None], _stripes(_hsv(0.02, 0.85, 0.85), p[:, 2], 0.03)
    )
    return [_part(body, colour)], {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}


def _egg_tray():
    parts = [trimesh.creation.box((0.15, 0.10, 0.035))]
    for x in (-0.05, 0.0, 0.05):
        for y in (-0.025, 0.025):
            parts.append(_translate(trimesh.creation.icosphere(2, 0.018), (x, y, 0.012)))
    # Invariant under a half turn about z: (x, y) -> (-x, -y).
    colour = lambda p: np.where(
        (p[:, 2] > 0.017)[:, None], _hsv(0.12, 0.5, 0.95)[None], _stripes(_hsv(0.55, 0.6, 0.8), p[:, 0] ** 2 * 40, 0.05)
    )
    mesh = trimesh.util.concatenate(parts)
    return [_part(mesh, colour)], {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}


def _bottle():
    profile = np.array([[0, -0.09], [0.032, -0.09], [0.034, 0.02], [0.014, 0.06], [0.012, 0.09], [0, 0.09]])
    mesh = trimesh.creation.revolve(profile, sections=40)
    colour = lambda p: np.where(
        (p[:, 2] > 0.055)[:, None], _hsv(0.0, 0.0, 0.2)[None], _stripes(_hsv(0.33, 0.7, 0.7), p[:, 2], 0.05)
    )
    return [_part(mesh, colour)], {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}


def _drill():
    body = trimesh.creation.box((0.16, 0.05, 0.07))
    handle = _translate(trimesh.creation.box((0.045, 0.045, 0.11)), (-0.03, 0, -0.085))
    nose = _translate(
        trimesh.creation.cylinder(
            0.012, 0.05, sections=16, transform=trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0))
        ),
        (0.1, 0, 0.01),
    )
    return [
        _part(body, lambda p: _gradient(p, 0.58, 0.75, 0.1)),
        _part(handle, lambda p: _stripes(_hsv(0.08, 0.9, 0.9), p[:, 2], 0.03)),
        _part(nose, lambda p: np.tile(_hsv(0, 0, 0.3), (len(p), 1))),
    ], {}


def _duck():
    body = trimesh.creation.icosphere(3, 0.045).apply_scale((1.25, 0.9, 0.8))
    head = _translate(trimesh.creation.icosphere(2, 0.027), (0.045, 0, 0.045))
    beak = _translate(
        trimesh.creation.cone(
            0.012, 0.03, sections=16, transform=trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0))
        ),
        (0.07, 0, 0.043),
    )
    return [
        _part(body, lambda p: _gradient(p, 0.12, 0.18, 0.06)),
        _part(head, lambda p: _gradient(p, 0.15, 0.3, 0.03)),
        _part(beak, lambda p: np.tile(_hsv(0.06, 0.95, 0.95), (len(p), 1))),
    ], {}


def _mug():
    cup = trimesh.creation.cylinder(0.04, 0.095, sections=40)
    handle = _translate(
        trimesh.creation.torus(
            0.028,
            0.008,
            major_sections=24,
            minor_sections=10,
            transform=trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)),
        ),
        (0.045, 0, 0),
    )
    colour = lambda p: (
        _hsv(0.62, 0.2, 0.95)[None] * (0.55 + 0.45 * (np.arctan2(p[:, 1], p[:, 0]) / np.pi * 0.5 + 0.5))[:, None]
    )
    return [_part(cup, colour), _part(handle, lambda p: np.tile(_hsv(0.95, 0.8, 0.8), (len(p), 1)))], {}


def _puncher():
    base = trimesh.creation.box((0.12, 0.07, 0.03))
    tower = _translate(trimesh.creation.cylinder(0.02, 0.07, sections=24), (0.035, 0.015, 0.05))
    lever = _translate(trimesh.creation.box((0.09, 0.025, 0.012)), (-0.01, -0.015, 0.03))
    return [
        _part(base, lambda p: _gradient(p, 0.0, 0.1, 0.07)),
        _part(tower, lambda p: _stripes(_hsv(0.45, 0.7, 0.8), p[:, 2], 0.025)),
        _part(lever, lambda p: np.tile(_hsv(0.75, 0.6, 0.6), (len(p), 1))),
    ], {}


def _lamp():
    foot = trimesh.creation.cylinder(0.04, 0.015, sections=32)
    arm = _translate(
        trimesh.creation.box((0.015, 0.015, 0.12)).apply_transform(
            trimesh.transformations.rotation_matrix(0.5, (0, 1, 0))
        ),
        (0.025, 0, 0.06),
    )
    shade = _translate(
        trimesh.creation.cone(
            0.035, 0.05, sections=24, transform=trimesh.transformations.rotation_matrix(2.2, (0, 1, 0))
        ),
        (0.06, 0, 0.12),
    )
    return [
        _part(foot, lambda p: _gradient(p, 0.8, 0.9, 0.04)),
        _part(arm, lambda p: np.tile(_hsv(0, 0, 0.6), (len(p), 1))),
        _part(shade, lambda p: _gradient(p, 0.1, 0.5, 0.04)),
    ], {}


def _ape():
    body = trimesh.creation.capsule(0.05, 0.028, count=(16, 16))
    arm = _translate(
        trimesh.creation.capsule(0.05, 0.012, count=(10, 10)).apply_transform(
            trimesh.transformations.rotation_matrix(1.0, (1, 0, 0))
        ),
        (0.0, 0.04, 0.02),
    )
    head = _translate(trimesh.creation.icosphere(2, 0.025), (0.01, -0.005, 0.075))
    return [
        _part(body, lambda p: _gradient(p, 0.05, 0.1, 0.05)),
        _part(arm, lambda p: np.tile(_hsv(0.02, 0.7, 0.5), (len(p), 1))),
        _part(head, lambda p: _gradient(p, 0.0, 0.15, 0.03)),
    ], {}


_BUILTIN = [
    ("can", _can),
    ("egg_tray", _egg_tray),
    ("bottle", _bottle),
    ("drill", _drill),
    ("duck", _duck),
    ("mug", _mug),
    ("puncher", _puncher),
    ("lamp", _lamp),
    ("ape", _ape),
]


def models_info_entry(mesh: trimesh.Trimesh, symmetries: dict) -> dict:
    """BOP ``models_info`` entry (mm) of a metre mesh."""
    hull = mesh.convex_hull.vertices * 1000.0
    diameter = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))
    lo, hi = mesh.bounds * 1000.0
    entry = {
        "diameter": diameter,
        "min_x": lo[0],
        "min_y": lo[1],
        "min_z": lo[2],
        "size_x": hi[0] - lo[0],
        "size_y": hi[1] - lo[1],
        "size_z": hi[2] - lo[2],
    }
    entry = {k: float(v) for k, v in entry.items()}
    entry.update(symmetries)
    return entry


def _rest_poses(mesh: trimesh.Trimesh, max_poses: int = 4):
    transforms, probabilities = mesh.convex_hull.compute_stable_poses(n_samples=1)
    keep = np.argsort(probabilities)[::-1][:max_poses]
    p = probabilities[keep]
    return transforms[keep], p / p.sum()


def _catalogue_object(obj_id, name, mesh, info):
    rest, prob = _rest_poses(mesh)
    return CatalogueObject(obj_id, name, mesh, info, rest, prob)


def builtin_catalogue() -> list[CatalogueObject]:
    """The built-in objects (ids 1..9), centred on their bounding box."""
    objects = []
    for obj_id, (name, make) in enumerate(_BUILTIN, start=1):
        parts, symmetries = make()
        mesh = trimesh.util.concatenate(parts)
        if not symmetries:
            mesh.apply_translation(-mesh.bounds.mean(axis=0))
        objects.append(_catalogue_object(obj_id, name, mesh, models_info_entry(mesh, symmetries)))
    return objects


def load_bop_catalogue(models_dir) -> list[CatalogueObject]:
    """Every object of a BOP models directory (PLY in mm, with vertex colours)."""
    models_dir = pathlib.Path(models_dir)
    path = models_dir / "models_info.json"
    if not path.is_file():
        raise bop.BopFormatError(f"{path}: file not found")
    infos = json.loads(path.read_text())
    objects = []
    for key in sorted(infos, key=int):
        ply = models_dir / f"obj_{int(key):06d}.ply"
        if not ply.is_file():
            raise bop.BopFormatError(f"{ply}: model file not found")
        mesh = trimesh.load(ply, process=False)
        mesh.apply_scale(0.001)
        if mesh.visual.kind != "vertex":
            mesh.visual.vertex_colors = np.tile([180, 180, 180, 255], (len(mesh.vertices), 1)).astype(np.uint8)
        objects.append(_catalogue_object(int(key), ply.stem, mesh, infos[key]))
    return objects


def load_catalogue(spec: str) -> list[CatalogueObject]:
    """``"builtin"`` or the path of a BOP models directory."""
    return builtin_catalogue() if spec == "builtin" else load_bop_catalogue(spec)


def write_bop_models(objects: list[CatalogueObject], models_dir) -> None:
    """Writes ``obj_XXXXXX.ply`` (mm, vertex colours and normals) and ``models_info.json``."""
    models_dir = pathlib.Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    for o in objects:
        mesh = o.mesh.copy()
        mesh.apply_scale(1000.0)
        (models_dir / f"obj_{o.obj_id:06d}.ply").write_bytes(
            trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
        )
    info = {str(o.obj_id): o.info for o in objects}
    (models_dir / "models_info.json").write_text(json.dumps(info, indent=2))
