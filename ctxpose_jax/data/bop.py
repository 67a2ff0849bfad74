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

from ctxpose_jax.data.dataset import PoseDataset, ensure_ids, read_depth, read_image
from ctxpose_jax.data.input_pipeline import Frame, Instance, bbox_of
from ctxpose_jax.lib3d import symmetry

__all__ = [
    "BopFormatError",
    "write_results_csv",
    "ObjectInfo",
    "load_models_info",
    "load_model_points",
    "load_scene_camera",
    "gt_entries",
    "load_scene_gt",
    "Estimate",
    "load_results_csv",
    "load_scene_gt_info",
    "BopDataset",
]

MM = 1e-3  # BOP millimetres to library metres
#: metres: a rendered GT surface this far behind the measured depth still counts as
#: visible (BOP's ``delta`` of 15 mm in its visibility test)
VISIBILITY_TOLERANCE = 0.015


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


def _field(entry: dict, key: str, path: pathlib.Path, where: str, size: int | None = None, integer: bool = False):
    if not isinstance(entry, dict) or key not in entry:
        raise BopFormatError(f"{path}: {where} has no field '{key}'")
    value = entry[key]
    if integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BopFormatError(f"{path}: {where} field '{key}' must be an integer, got {value!r}")
        return value
    if size is not None:
        try:
            value = np.asarray(value, dtype=np.float64)
            numbers = value.size == size and bool(np.all(np.isfinite(value)))
        except (TypeError, ValueError):  # text, or nested objects
            numbers = False
        if not numbers:
            raise BopFormatError(f"{path}: {where} field '{key}' must be {size} finite numbers, got {entry[key]!r}")
    return value


def load_models_info(models_dir, max_sym_disc_step: float = 0.01) -> dict[int, ObjectInfo]:
    """``models_info.json`` of a models directory: diameters and symmetries (metres)."""
    path = pathlib.Path(models_dir) / "models_info.json"
    infos = {}
    for key, entry in _read_json(path).items():
        diameter = float(_field(entry, "diameter", path, f"object {key}", size=1)) * MM
        sym_R, sym_t = symmetry.symmetry_transformations(entry, max_sym_disc_step, unit_scale=MM)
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
        # Required: BOP always writes it, and a silent 1.0 on 0.1 mm data puts clouds metres off.
        scale = float(_field(entry, "depth_scale", path, f"image {key}", size=1))
        cameras[int(key)] = {"K": K, "depth_scale": scale}
    return cameras


def load_scene_gt(scene_dir) -> dict[int, list[dict]]:
    """``scene_gt.json``: per image a list of ``{obj_id, R (3, 3), t (3,) metres}``."""
    path = pathlib.Path(scene_dir) / "scene_gt.json"
    return {int(key): gt_entries(entries, path, key) for key, entries in _read_json(path).items()}


def gt_entries(entries, path, image) -> list[dict]:
    """One image's ``scene_gt.json`` entries as ``{obj_id, R (3, 3), t (3,) metres}``; ``path`` and
    ``image`` name them in a ``BopFormatError``."""
    path = pathlib.Path(path)
    if not isinstance(entries, list):
        raise BopFormatError(f"{path}: image {image} must hold a list of ground-truth entries")
    items = []
    for k, entry in enumerate(entries):
        where = f"image {image} instance {k}"
        items.append(
            {
                "obj_id": _field(entry, "obj_id", path, where, integer=True),
                "R": _field(entry, "cam_R_m2c", path, where, size=9).reshape(3, 3),
                "t": _field(entry, "cam_t_m2c", path, where, size=3) * MM,
            }
        )
    return items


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
                estimates.append(
                    Estimate(
                        int(row["scene_id"]),
                        int(row["im_id"]),
                        int(row["obj_id"]),
                        float(row["score"]),
                        R,
                        t,
                        float(row["time"]),
                    )
                )
            except ValueError as err:
                raise BopFormatError(f"{path}: line {line}: {err}") from err
    return estimates


def write_results_csv(path, estimates) -> None:
    """Writes ``estimates`` (:class:`Estimate`, ``t`` in metres) as a BOP19 results file
    (``scene_id,im_id,obj_id,score,R,t,time``; ``R`` row-major, ``t`` in mm, ``time`` the
    image's seconds, -1 if unknown), atomically; :func:`load_results_csv` and the BOP toolkit's
    ``eval_bop19_pose.py`` read it."""
    import io

    from ctxpose_jax.utils import files

    out = io.StringIO()
    out.write("scene_id,im_id,obj_id,score,R,t,time\n")
    for e in estimates:
        R, t = np.asarray(e.R, np.float64).reshape(9), np.asarray(e.t, np.float64).reshape(3) / MM
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.isfinite(e.score)):
            raise ValueError(f"estimate of object {e.obj_id} in image {e.im_id}: non-finite pose or score")
        out.write(
            f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{float(e.score):.6g},"
            f"{' '.join(f'{v:.9g}' for v in R)},{' '.join(f'{v:.6f}' for v in t)},{float(e.time):.6f}\n"
        )
    files.write_text_atomically(path, out.getvalue())


def load_scene_gt_info(scene_dir) -> dict[int, list[dict]] | None:
    """``scene_gt_info.json``, or None if absent: per image a list of
    ``{bbox_visib (x, y, w, h) pixels, px_count_visib, visib_fract}`` (the fields
    the datasets use)."""
    path = pathlib.Path(scene_dir) / "scene_gt_info.json"
    if not path.is_file():
        return None
    info = {}
    for key, entries in _read_json(path).items():
        items = []
        for k, entry in enumerate(entries):
            where = f"image {key} instance {k}"
            items.append(
                {
                    "bbox_visib": tuple(int(v) for v in _field(entry, "bbox_visib", path, where, size=4)),
                    "px_count_visib": int(_field(entry, "px_count_visib", path, where, size=1)),
                    "visib_fract": float(_field(entry, "visib_fract", path, where, size=1)),
                }
            )
        info[int(key)] = items
    return info


class BopDataset(PoseDataset):
    """Object instances of a BOP dataset split (lm, lmo, ycbv, tless, or our
    synthetic output), in metres.

    Args:
      root: dataset root (with ``models/`` or ``models_eval/``).
      split: split directory (``train``, ``test``, ``train_pbr``, ...).
      models: models subdirectory.
      object_ids: objects to use (default: every object of ``models_info.json``);
        instances of other objects are left out.
      symmetric_ids: objects treated as symmetric (default: those with any
        symmetry in ``models_info.json``).
      min_visib_fract: leave out instances less visible than this (needs
        ``scene_gt_info.json``).
      render_missing_masks: where ``mask_visib/`` is absent, render the visible
        masks from the GT poses with the synthetic renderer instead of failing.
      depth_optional: a scene without ``depth/`` (e.g. RGB-only test images, for
        segmentation) gives frames whose depth is all zeros (no measurement), so
        every pose instance of it is lost for lack of depth; its rendered masks then
        skip the depth visibility test (occluders that are not annotated count as
        visible). Otherwise a missing depth image is an error.
      image_ids: only the images of these ids (in every scene of the split; default:
        all); an id that no scene has is an error naming the split.
      cached_frames: decoded frames kept in memory.
    """

    def __init__(
        self,
        root,
        split: str = "test",
        models: str = "models",
        object_ids=None,
        symmetric_ids=None,
        min_visib_fract: float = 0.0,
        render_missing_masks: bool = False,
        depth_optional: bool = False,
        image_ids=None,
        cached_frames: int = 2048,
    ):
        self.root = pathlib.Path(root)
        models_dir = self.root / models
        infos = load_models_info(models_dir)
        self.object_ids = ensure_ids(object_ids, list(infos), str(models_dir / "models_info.json"))
        self.symmetric_ids = (
            set(o for o in self.object_ids if infos[o].symmetric)
            if symmetric_ids is None
            else set(ensure_ids(symmetric_ids, self.object_ids, "symmetric_ids"))
        )
        raw_info = _read_json(models_dir / "models_info.json")
        self.symmetry_info = {o: raw_info[str(o)] for o in self.object_ids}
        self.diameters = {o: infos[o].diameter for o in self.object_ids}
        self.model_vertices = {o: load_model_points(models_dir, o) for o in self.object_ids}
        self._models_dir = models_dir
        self._meshes = {}
        self.render_missing_masks = render_missing_masks
        self.depth_optional = depth_optional
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise BopFormatError(f"{split_dir}: split directory not found")
        wanted = None if image_ids is None else {int(i) for i in image_ids}
        self._scenes, self._instances, seen = {}, [], set()
        for scene_dir in sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()):
            gt, cameras, info = load_scene_gt(scene_dir), load_scene_camera(scene_dir), load_scene_gt_info(scene_dir)
            self._scenes[scene_dir] = (gt, cameras, info)
            seen.update(gt)
            for im_id, entries in sorted(gt.items()):
                if wanted is not None and im_id not in wanted:
                    continue
                if im_id not in cameras:
                    raise BopFormatError(f"{scene_dir / 'scene_camera.json'}: no camera for image {im_id}")
                if info is not None and len(info.get(im_id, ())) != len(entries):
                    raise BopFormatError(
                        f"{scene_dir / 'scene_gt_info.json'}: image {im_id} has "
                        f"{len(info.get(im_id, ()))} entries, scene_gt.json {len(entries)}"
                    )
                for k, e in enumerate(entries):
                    if e["obj_id"] not in infos:
                        raise BopFormatError(
                            f"{scene_dir / 'scene_gt.json'}: image {im_id} has object {e['obj_id']}, "
                            f"which {models_dir / 'models_info.json'} does not list"
                        )
                    if e["obj_id"] not in self.object_ids:
                        continue
                    if min_visib_fract > 0:
                        if info is None:
                            raise BopFormatError(f"{scene_dir}: min_visib_fract needs scene_gt_info.json")
                        if info[im_id][k]["visib_fract"] < min_visib_fract:
                            continue
                    self._instances.append((scene_dir, im_id, k))
        if wanted is not None and wanted - seen:
            raise BopFormatError(f"{split_dir}: no scene has images {sorted(wanted - seen)} (image_ids)")
        self._init_cache(cached_frames)

    def __len__(self) -> int:
        return len(self._instances)

    def _image_path(self, scene_dir, sub, im_id):
        for ext in (".png", ".jpg", ".tif"):
            p = scene_dir / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        raise FileNotFoundError(f"{scene_dir / sub / f'{im_id:06d}.png'}: missing image")

    def _read_frame(self, scene_dir, im_id):
        import cv2

        gt, cameras, _ = self._scenes[scene_dir]
        bgr = read_image(self._image_path(scene_dir, "rgb", im_id), cv2.IMREAD_COLOR)
        cam = cameras[im_id]
        if self.depth_optional and not (scene_dir / "depth").is_dir():
            depth = np.zeros(bgr.shape[:2], np.float32)
        else:
            depth = read_depth(self._image_path(scene_dir, "depth", im_id), cam["depth_scale"], bgr.shape[:2])
        frame = Frame(np.ascontiguousarray(bgr[..., ::-1]), depth, cam["K"], str(scene_dir / f"{im_id:06d}"))
        masks = None
        if not (scene_dir / "mask_visib").is_dir():
            if not self.render_missing_masks:
                raise FileNotFoundError(
                    f"{scene_dir / 'mask_visib'}: missing (pass render_missing_masks=True "
                    "to render masks from the GT poses)"
                )
            masks = self._render_masks(gt[im_id], cam["K"], depth)
        return frame, masks

    def _render_masks(self, entries, K, depth):
        """Visible masks of the GT-posed models: a rendered pixel of an object is
        visible unless the measured depth lies more than :data:`VISIBILITY_TOLERANCE`
        in front of it (BOP's visibility test, ``bop19`` mode, on z rather than ray
        distance), so occluders that are not annotated (LM-O's bench vise) stay
        out of the masks."""
        from ctxpose_jax.lib3d import render

        meshes = [self.model_mesh(e["obj_id"]) for e in entries]
        poses = [(e["R"], e["t"]) for e in entries]
        out = render.render_depth(meshes, poses, K, depth.shape[1], depth.shape[0])
        agrees = (depth == 0) | (out.depth <= depth + VISIBILITY_TOLERANCE)
        return [(out.instance == k) & agrees for k in range(len(entries))]

    def model_mesh(self, obj_id: int):
        """The object's PLY model in metres (loaded once)."""
        import trimesh

        if obj_id not in self._meshes:
            mesh = trimesh.load(self._models_dir / f"obj_{int(obj_id):06d}.ply", process=False)
            mesh.apply_scale(MM)
            self._meshes[obj_id] = mesh
        return self._meshes[obj_id]

    def instance(self, i: int):
        import cv2

        scene_dir, im_id, k = self._instances[i]
        frame, rendered = self.cached_frame(scene_dir, im_id)
        gt, _, info = self._scenes[scene_dir]
        e = gt[im_id][k]
        if rendered is not None:
            mask = rendered[k]
        else:
            mask = read_image(scene_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png", cv2.IMREAD_UNCHANGED) > 0
        if mask.shape != frame.depth.shape:
            raise ValueError(
                f"{scene_dir}/mask_visib/{im_id:06d}_{k:06d}.png: mask {mask.shape} and frame "
                f"{frame.depth.shape} differ in size"
            )
        bbox = tuple(info[im_id][k]["bbox_visib"]) if info is not None and rendered is None else bbox_of(mask)
        return frame, Instance(e["obj_id"], mask, bbox, e["R"], e["t"])

    def frame_key(self, i: int) -> tuple[int, int]:
        return self.key(i)[:2]

    def obj_id(self, i: int) -> int:
        scene_dir, im_id, k = self._instances[i]
        return int(self._scenes[scene_dir][0][im_id][k]["obj_id"])

    def visib_fract(self, i: int) -> float | None:
        scene_dir, im_id, k = self._instances[i]
        info = self._scenes[scene_dir][2]
        return None if info is None else info[im_id][k]["visib_fract"]

    def key(self, i: int) -> tuple[int, int, int]:
        """``(scene_id, im_id, gt_index)`` of instance ``i``."""
        scene_dir, im_id, k = self._instances[i]
        return int(scene_dir.name), im_id, k
