"""Reading RGB-D frames from files: the colour image as RGB, the depth in metres, the camera,
visible masks, and the images of a BOP scene or split (with or without ground truth).

A camera file is JSON with ``cam_K`` (9 numbers, row-major, as the entries of BOP's
``scene_camera.json``) or ``K`` (3 x 3) or ``fx``, ``fy``, ``cx``, ``cy`` (BOP's ``camera.json``),
and ``depth_scale`` (millimetres per unit of the 16-bit depth PNG, default 1); or a BOP
``scene_camera.json`` itself (image id -> such an entry). Every reader raises ``ValueError``
naming the file and what is wrong with it.

Conventions: metres, OpenCV pinhole ``K``, colour as RGB (OpenCV reads BGR; converted here).
"""

from __future__ import annotations

import json
import pathlib
import re
from typing import NamedTuple

import numpy as np

from ctxpose_jax.data import dataset

__all__ = ["RGBDFrame", "read_camera", "read_rgb", "read_frame", "read_masks", "read_scene_frame",
           "scene_image_ids", "scene_directories", "read_targets", "read_ground_truth"]  # fmt: skip


class RGBDFrame(NamedTuple):
    """One frame as :meth:`ctxpose_jax.inference.predictor.Predictor.predict` takes it."""

    rgb: np.ndarray  #: (H, W, 3) uint8, red first
    depth: np.ndarray  #: (H, W) float32 metres, 0 where there is no measurement
    K: np.ndarray  #: (3, 3) OpenCV pinhole camera matrix


def read_camera(path, image_id: int | None = None) -> tuple[np.ndarray, float]:
    """``(K, depth_scale)`` from a camera JSON file (see the module docstring). A BOP
    ``scene_camera.json`` of several images needs ``image_id``."""
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read camera JSON ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a camera file holds a JSON object, got {type(data).__name__}")
    if data and all(isinstance(v, dict) for v in data.values()):  # BOP scene_camera.json: image id -> camera
        if image_id is None:
            if len(data) != 1:
                raise ValueError(f"{path}: holds the cameras of {len(data)} images; give the image id (--image-id)")
            data = next(iter(data.values()))
        elif str(int(image_id)) in data:
            data = data[str(int(image_id))]
        else:
            raise ValueError(f"{path}: no camera for image {image_id}")
    if "cam_K" in data:
        K = np.asarray(data["cam_K"], np.float64)
    elif "K" in data:
        K = np.asarray(data["K"], np.float64)
    elif all(k in data for k in ("fx", "fy", "cx", "cy")):
        K = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], np.float64)
    else:
        raise ValueError(f"{path}: needs 'cam_K' (9 numbers), 'K' (3 x 3) or 'fx', 'fy', 'cx', 'cy'")
    if K.size != 9:
        raise ValueError(f"{path}: camera matrix must have 9 entries, got {K.size}")
    return K.reshape(3, 3), float(data.get("depth_scale", 1.0))


def read_rgb(path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of a colour image file (PNG, JPEG, ...)."""
    import cv2

    return np.ascontiguousarray(dataset.read_image(path, cv2.IMREAD_COLOR)[..., ::-1])


def read_frame(rgb_path, depth_path, camera_path, image_id: int | None = None) -> RGBDFrame:
    """The frame of a colour image, a depth image (16-bit PNG or float TIFF in units of the
    camera's ``depth_scale`` mm; :func:`ctxpose_jax.data.dataset.read_depth`) and a camera file
    (``image_id``: the entry of a ``scene_camera.json`` holding several images)."""
    rgb = read_rgb(rgb_path)
    K, depth_scale = read_camera(camera_path, image_id)
    return RGBDFrame(rgb, dataset.read_depth(depth_path, depth_scale, rgb.shape[:2]), K)


def scene_image_ids(scene_dir) -> list[int]:
    """The image ids of a BOP scene directory, as its ``scene_camera.json`` lists them."""
    path = pathlib.Path(scene_dir) / "scene_camera.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read the scene's cameras ({err})") from err
    try:
        return sorted(int(k) for k in data)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: keys must be image ids ({err})") from err


def scene_directories(path) -> list[pathlib.Path]:
    """``[path]`` for a BOP scene directory (it has ``scene_camera.json``), else the scene
    directories of the BOP split at ``path`` (its numbered subdirectories), in order."""
    path = pathlib.Path(path)
    if (path / "scene_camera.json").is_file():
        return [path]
    scenes = sorted(p for p in path.glob("*") if p.name.isdigit() and (p / "scene_camera.json").is_file())
    if not scenes:
        raise ValueError(f"{path}: neither a BOP scene (scene_camera.json) nor a split of scenes")
    return scenes


def read_scene_frame(scene_dir, image_id: int) -> RGBDFrame:
    """Image ``image_id`` of a BOP scene: ``rgb/`` (PNG or JPEG), ``depth/`` and the
    ``scene_camera.json`` entry (``depth_scale`` from it); ground truth is not needed."""
    scene, stem = pathlib.Path(scene_dir), f"{int(image_id):06d}"
    found = [p for p in (scene / "rgb" / f"{stem}.png", scene / "rgb" / f"{stem}.jpg") if p.is_file()]
    rgb_path = found[0] if found else scene / "rgb" / f"{stem}.png"
    return read_frame(rgb_path, scene / "depth" / f"{stem}.png", scene / "scene_camera.json", image_id)


def read_targets(path) -> dict[tuple[int, int], list[int]]:
    """``{(scene_id, im_id): [obj_id, ...]}`` of a BOP ``test_targets_bop19.json`` (the
    images and objects a BOP submission is evaluated on)."""
    path = pathlib.Path(path)
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read the targets ({err})") from err
    targets: dict[tuple[int, int], list[int]] = {}
    if not isinstance(entries, list):
        raise ValueError(f"{path}: targets are a JSON list of {{scene_id, im_id, obj_id, inst_count}}")
    for k, entry in enumerate(entries):
        try:
            key = (int(entry["scene_id"]), int(entry["im_id"]))
            targets.setdefault(key, []).append(int(entry["obj_id"]))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: entry {k} needs integer scene_id, im_id and obj_id ({err})") from err
    return targets


def read_ground_truth(path, image_id: int) -> list[dict]:
    """Image ``image_id``'s ground truth, ``[{obj_id, R (3, 3), t (3,) metres}]``, from a BOP
    ``scene_gt.json`` (image id -> entries) or a JSON list of one image's entries (as the frames in
    ``tests/data`` store them in ``gt.json``); :func:`ctxpose_jax.data.bop.gt_entries` reads them."""
    from ctxpose_jax.data import bop

    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read the ground truth ({err})") from err
    entries = data.get(str(int(image_id))) if isinstance(data, dict) else data
    if entries is None:
        raise ValueError(f"{path}: no ground truth for image {image_id}")
    return bop.gt_entries(entries, path, image_id)


def read_masks(path, image_id: int | None = None) -> dict[int, np.ndarray]:
    """``{obj_id: (H, W) bool}`` visible masks from ``path``: a label image (each non-zero
    value an object id); a directory of one PNG per object named ``..._obj_NNNNNN.png`` (the
    object id, as the frames in ``tests/data`` store them); or a BOP ``mask_visib`` directory
    (``{im_id:06d}_{k:06d}.png``, ``k`` the ``k``-th entry of the image in the ``scene_gt.json``
    beside the directory, which gives its object id; ``image_id`` may be left out when the
    directory holds one image)."""
    import cv2

    path = pathlib.Path(path)
    if path.is_file():
        labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if labels is None or labels.ndim != 2:
            raise ValueError(f"{path}: missing, unreadable or not a single-channel label image")
        return {int(v): labels == v for v in np.unique(labels) if v != 0}
    if not path.is_dir():
        raise ValueError(f"{path}: masks must be a label image or a directory of mask images")
    per_object = {int(m.group(1)): n for n in sorted(path.glob("*obj_*.png"))
                  if (m := re.fullmatch(r".*obj_(\d+)\.png", n.name))}  # fmt: skip
    if per_object:
        return {o: _read_mask(name, o) for o, name in per_object.items()}
    names = [n for n in sorted(path.glob("*_*.png")) if re.fullmatch(r"\d+_\d+", n.stem)]
    images = sorted({int(n.stem.split("_")[0]) for n in names})
    if not images:
        raise ValueError(
            f"{path}: no masks: neither BOP mask_visib files (IIIIII_KKKKKK.png) "
            "nor one file per object (*obj_NNNNNN.png)"
        )
    if image_id is None:
        if len(images) != 1:
            raise ValueError(f"{path}: holds the masks of {len(images)} images; give the image id (--image-id)")
        image_id = images[0]
    from ctxpose_jax.data import bop

    entries = bop.load_scene_gt(path.parent).get(int(image_id))
    if entries is None:
        raise ValueError(f"{path.parent / 'scene_gt.json'}: no ground-truth entries for image {image_id}")
    return {int(e["obj_id"]): _read_mask(path / f"{int(image_id):06d}_{k:06d}.png", e["obj_id"])
            for k, e in enumerate(entries)}  # fmt: skip


def _read_mask(name: pathlib.Path, obj_id) -> np.ndarray:
    import cv2

    mask = cv2.imread(str(name), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ValueError(f"{name}: missing or unreadable mask of object {obj_id}")
    return mask > 0
