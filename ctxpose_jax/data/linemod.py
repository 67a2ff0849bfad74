"""DenseFusion's preprocessed LineMOD layout (``Linemod_preprocessed``): reader and
an exporter from any BOP dataset (for tests, and for training the reference code
on our synthetic data).

Layout (DenseFusion's ``Linemod_preprocessed``)::

    ROOT/data/XX/rgb/NNNN.png, depth/NNNN.png (uint16 mm), mask/NNNN.png (255 = object)
    ROOT/data/XX/gt.yml       {frame: [{cam_R_m2c, cam_t_m2c (mm), obj_bb [x, y, w, h], obj_id}]}
    ROOT/data/XX/info.yml     {frame: {cam_K, depth_scale}}
    ROOT/data/XX/train.txt, test.txt   one 4-digit frame number per line
    ROOT/segnet_results/XX_label/NNNN_label.png   predicted masks (255 = object)
    ROOT/models/obj_XX.ply (mm), models/models_info.yml

Quirks kept: a frame's ``gt.yml`` entry may list several objects (object 2 in
LineMOD): the one with ``obj_id == XX`` is used. The reference's symmetric objects
are 10 (eggbox) and 11 (glue). Split ``"eval"`` reads test frames with the
segmentation masks and the box of their largest connected region, as
``eval_linemod.py``; ``"test"`` and ``"train"`` use the GT masks and boxes.
Everything returned is in metres.
"""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np

from ctxpose_jax.data import bop
from ctxpose_jax.data.dataset import PoseDataset, ensure_ids, read_depth, read_image
from ctxpose_jax.data.input_pipeline import Frame, Instance, largest_region_bbox

__all__ = ["LINEMOD_OBJECTS", "LINEMOD_SYMMETRIC", "LINEMOD_K", "LinemodDataset", "export_linemod"]

LINEMOD_OBJECTS = (1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15)
LINEMOD_SYMMETRIC = (10, 11)
LINEMOD_K = np.array([[572.41140, 0.0, 325.26110], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _yaml_load(path: pathlib.Path):
    import yaml

    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return yaml.load(path.read_text(), Loader=yaml.CSafeLoader if hasattr(yaml, "CSafeLoader") else yaml.SafeLoader)
    except yaml.YAMLError as err:
        raise bop.BopFormatError(f"{path}: cannot read YAML ({err})") from err


class LinemodDataset(PoseDataset):
    """Instances of a ``Linemod_preprocessed`` copy.

    Args:
      root: the ``Linemod_preprocessed`` directory.
      split: ``"train"``, ``"test"`` (GT masks) or ``"eval"`` (segmentation masks).
      object_ids: objects to read (default: every ``data/XX`` present).
      symmetric_ids: objects treated as symmetric (default 10 and 11).
      test_stride: keep every n-th test frame (the reference validates on every 10th).
    """

    def __init__(
        self,
        root,
        split: str = "train",
        object_ids=None,
        symmetric_ids=LINEMOD_SYMMETRIC,
        test_stride: int = 1,
        cached_frames: int = 2048,
    ):
        if split not in ("train", "test", "eval"):
            raise ValueError(f"split must be 'train', 'test' or 'eval', got {split!r}")
        self.root, self.split = pathlib.Path(root), split
        data = self.root / "data"
        if not data.is_dir():
            raise FileNotFoundError(f"{data}: not found (is {self.root} a Linemod_preprocessed directory?)")
        present = sorted(int(p.name) for p in data.iterdir() if p.is_dir() and p.name.isdigit())
        self.object_ids = ensure_ids(object_ids, present, str(data))
        self.symmetric_ids = set(o for o in symmetric_ids if o in self.object_ids)
        info_path = self.root / "models" / "models_info.yml"
        models_info = _yaml_load(info_path)
        self.diameters, self.model_vertices, self.symmetry_info = {}, {}, {}
        for o in self.object_ids:
            if o not in models_info or "diameter" not in models_info[o]:
                raise bop.BopFormatError(f"{info_path}: object {o} has no 'diameter'")
            self.diameters[o] = float(models_info[o]["diameter"]) * bop.MM
            self.model_vertices[o] = _ply_vertices(self.root / "models" / f"obj_{o:02d}.ply")
            self.symmetry_info[o] = {k: v for k, v in models_info[o].items() if k.startswith("symmetries")}
        self._gt, self._info, self._instances = {}, {}, []
        list_name = "train.txt" if split == "train" else "test.txt"
        for o in self.object_ids:
            folder = data / f"{o:02d}"
            self._gt[o] = _yaml_load(folder / "gt.yml")
            info_file = folder / "info.yml"
            self._info[o] = _yaml_load(info_file) if info_file.is_file() else {}
            list_path = folder / list_name
            if not list_path.is_file():
                raise FileNotFoundError(f"{list_path}: file not found")
            frames = [int(line) for line in list_path.read_text().split()]
            if split != "train":
                frames = frames[::test_stride]
            for frame_id in frames:
                if frame_id not in self._gt[o]:
                    raise bop.BopFormatError(f"{folder / 'gt.yml'}: no entry for frame {frame_id:04d}")
                self._instances.append((o, frame_id))
        self._init_cache(cached_frames)

    def __len__(self) -> int:
        return len(self._instances)

    def frame_key(self, i: int) -> tuple[int, int]:
        """``(obj_id, frame_id)``: LineMOD annotates one object per frame."""
        return self._instances[i]

    def obj_id(self, i: int) -> int:
        return self._instances[i][0]

    def key(self, i: int) -> tuple[int, int]:
        """``(obj_id, frame_id)`` (one instance per frame)."""
        return self._instances[i]

    def _read_frame(self, obj_id: int, frame_id: int) -> Frame:
        folder = self.root / "data" / f"{obj_id:02d}"
        bgr = read_image(folder / "rgb" / f"{frame_id:04d}.png", cv2.IMREAD_COLOR)
        info = self._info[obj_id].get(frame_id, {})
        K = np.asarray(info["cam_K"], np.float64).reshape(3, 3) if "cam_K" in info else LINEMOD_K
        depth = read_depth(folder / "depth" / f"{frame_id:04d}.png", float(info.get("depth_scale", 1.0)), bgr.shape[:2])
        return Frame(np.ascontiguousarray(bgr[..., ::-1]), depth, K, f"{folder}/{frame_id:04d}")

    def instance(self, i: int):
        obj_id, frame_id = self._instances[i]
        frame = self.cached_frame(obj_id, frame_id)
        entries = [e for e in self._gt[obj_id][frame_id] if int(e.get("obj_id", -1)) == obj_id]
        gt_path = self.root / "data" / f"{obj_id:02d}" / "gt.yml"
        if not entries:
            raise bop.BopFormatError(f"{gt_path}: frame {frame_id:04d} has no entry with obj_id {obj_id}")
        e = entries[0]
        R = np.asarray(e["cam_R_m2c"], np.float64).reshape(3, 3)
        t = np.asarray(e["cam_t_m2c"], np.float64).reshape(3) * bop.MM
        if self.split == "eval":
            path = self.root / "segnet_results" / f"{obj_id:02d}_label" / f"{frame_id:04d}_label.png"
            mask = read_image(path, cv2.IMREAD_UNCHANGED) == 255
            bbox = largest_region_bbox(mask)
        else:
            path = self.root / "data" / f"{obj_id:02d}" / "mask" / f"{frame_id:04d}.png"
            label = read_image(path, cv2.IMREAD_UNCHANGED)
            mask = (label[..., 0] if label.ndim == 3 else label) == 255
            bbox = tuple(int(v) for v in e["obj_bb"])
        if mask.ndim != 2 or mask.shape != frame.depth.shape:
            raise ValueError(f"{path}: mask {mask.shape} and depth {frame.depth.shape} differ in size")
        return frame, Instance(obj_id, mask, bbox, R, t)


def _ply_vertices(path: pathlib.Path) -> np.ndarray:
    import trimesh

    if not path.is_file():
        raise FileNotFoundError(f"{path}: model file not found")
    return np.asarray(trimesh.load(path, process=False).vertices, np.float64) * bop.MM


def export_linemod(bop_root, out, split: str = "train", test_every: int = 5, models: str = "models") -> dict:
    """Writes a BOP split in the ``Linemod_preprocessed`` layout.

    Each object gets a sequence ``data/XX`` of the frames where it is visible;
    every ``test_every``-th of them goes to ``test.txt``, the rest to
    ``train.txt``. ``gt.yml`` lists every annotated object of a frame (as
    LineMOD's object 2 does), and ``segnet_results`` holds the GT visible masks.

    Returns:
      ``{obj_id: number of frames}``.
    """
    import shutil

    import yaml

    bop_root, out = pathlib.Path(bop_root), pathlib.Path(out)
    models_dir = bop_root / models
    infos = json.loads((models_dir / "models_info.json").read_text())
    (out / "models").mkdir(parents=True, exist_ok=True)
    yaml_info = {}
    for key, entry in infos.items():
        shutil.copyfile(models_dir / f"obj_{int(key):06d}.ply", out / "models" / f"obj_{int(key):02d}.ply")
        yaml_info[int(key)] = {k: v for k, v in entry.items()}
    (out / "models" / "models_info.yml").write_text(yaml.safe_dump(yaml_info))
    sequences: dict[int, list] = {}
    for scene_dir in sorted(p for p in (bop_root / split).iterdir() if p.is_dir()):
        gt, cams = bop.load_scene_gt(scene_dir), bop.load_scene_camera(scene_dir)
        raw_gt = json.loads((scene_dir / "scene_gt.json").read_text())
        info = bop.load_scene_gt_info(scene_dir)
        for im_id, entries in sorted(gt.items()):
            for k, e in enumerate(entries):
                if info is not None and info[im_id][k]["px_count_visib"] == 0:
                    continue
                sequences.setdefault(e["obj_id"], []).append(
                    (scene_dir, im_id, k, raw_gt[str(im_id)], info, cams[im_id])
                )
    counts = {}
    for obj_id, frames in sorted(sequences.items()):
        folder = out / "data" / f"{obj_id:02d}"
        for sub in ("rgb", "depth", "mask"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        label_dir = out / "segnet_results" / f"{obj_id:02d}_label"
        label_dir.mkdir(parents=True, exist_ok=True)
        gt_yaml, info_yaml, train, test = {}, {}, [], []
        for n, (scene_dir, im_id, k, raw_entries, info, cam) in enumerate(frames):
            shutil.copyfile(scene_dir / "rgb" / f"{im_id:06d}.png", folder / "rgb" / f"{n:04d}.png")
            shutil.copyfile(scene_dir / "depth" / f"{im_id:06d}.png", folder / "depth" / f"{n:04d}.png")
            mask = cv2.imread(str(scene_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(folder / "mask" / f"{n:04d}.png"), np.repeat(mask[..., None], 3, axis=2))
            cv2.imwrite(str(label_dir / f"{n:04d}_label.png"), mask)
            entries = []
            for j, r in enumerate(raw_entries):
                bb = info[im_id][j]["bbox_visib"] if info is not None else [0, 0, 0, 0]
                entries.append(
                    {"cam_R_m2c": r["cam_R_m2c"], "cam_t_m2c": r["cam_t_m2c"], "obj_bb": bb, "obj_id": r["obj_id"]}
                )
            # The object of the sequence is not always listed first (as in LineMOD's object 2).
            gt_yaml[n] = entries[k:] + entries[:k] if n % 2 else entries
            info_yaml[n] = {"cam_K": cam["K"].ravel().tolist(), "depth_scale": float(cam["depth_scale"])}
            (test if n % test_every == test_every - 1 else train).append(f"{n:04d}")
        (folder / "gt.yml").write_text(yaml.safe_dump(gt_yaml))
        (folder / "info.yml").write_text(yaml.safe_dump(info_yaml))
        (folder / "train.txt").write_text("\n".join(train) + "\n")
        (folder / "test.txt").write_text("\n".join(test) + "\n")
        counts[obj_id] = len(frames)
    return counts
