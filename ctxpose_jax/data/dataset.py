"""What every pose dataset offers the input pipeline."""

from __future__ import annotations

import functools
import pathlib
from collections.abc import Sequence

import numpy as np

from ctxpose_jax.data import input_pipeline
from ctxpose_jax.data.loader import Loader
from ctxpose_jax.lib3d import symmetry

__all__ = ["PoseDataset"]


class PoseDataset:
    """Annotated object instances of RGB-D frames.

    Subclasses fill :attr:`object_ids`, :attr:`model_vertices`, :attr:`diameters`,
    :attr:`symmetric_ids`, :attr:`symmetry_info` and implement ``__len__`` and
    :meth:`instance`. The object index of an object (the networks' ``obj``) is its
    position in :attr:`object_ids`.
    """

    object_ids: list[int]
    model_vertices: dict[int, np.ndarray]  # metres
    diameters: dict[int, float]  # metres
    symmetric_ids: set[int]
    symmetry_info: dict[int, dict]  # BOP models_info entries (mm), for symmetry transformations

    def __len__(self) -> int:
        raise NotImplementedError

    def instance(self, i: int) -> tuple[input_pipeline.Frame, input_pipeline.Instance]:
        raise NotImplementedError

    def obj_id(self, i: int) -> int:
        """The object id of instance ``i`` (from the annotations, no image read)."""
        raise NotImplementedError

    def frame_key(self, i: int) -> tuple:
        """A key shared by the instances of one frame."""
        raise NotImplementedError

    def key(self, i: int) -> tuple:
        """A key naming instance ``i`` in its dataset (e.g. BOP's ``(scene_id, im_id, gt_index)``)."""
        raise NotImplementedError

    def model_mesh(self, obj_id: int):
        """The object's model as a ``trimesh.Trimesh`` in metres (for rendering its depth), or
        None where the dataset has no meshes."""
        return None

    def visib_fract(self, i: int) -> float | None:
        """The visible fraction of instance ``i`` from the annotations (None: not annotated)."""
        return None

    def frame_groups(self) -> list[list[int]]:
        """Instance indices grouped by frame, frames in dataset order."""
        groups: dict[tuple, list[int]] = {}
        for i in range(len(self)):
            groups.setdefault(self.frame_key(i), []).append(i)
        return list(groups.values())

    def frame_instances(self, group: Sequence[int]) -> tuple[input_pipeline.Frame, list[input_pipeline.Instance]]:
        """The frame of a :meth:`frame_groups` entry and its annotated instances."""
        pairs = [self.instance(i) for i in group]
        return pairs[0][0], [inst for _, inst in pairs]

    def frame_labels(self, group: Sequence[int]):
        """:meth:`frame_instances` plus the frame's ``(H, W)`` int32 segmentation labels
        (0 background, ``k + 1`` the visible pixels of object index ``k``)."""

        frame, instances = self.frame_instances(group)
        labels = input_pipeline.label_image(frame.rgb.shape[:2], [(self.index_of(i.obj_id), i.mask) for i in instances])
        return frame, instances, labels

    def _init_cache(self, frames: int):
        self._frames = functools.lru_cache(maxsize=frames)(self._read_frame)

    def cached_frame(self, *key):
        """The frame for ``key`` (decoded once while it stays in the cache)."""
        return self._frames(*key)

    def index_of(self, obj_id: int) -> int:
        try:
            return self.object_ids.index(obj_id)
        except ValueError:
            raise ValueError(f"unknown object id {obj_id}; this dataset has {self.object_ids}") from None

    def sample(self, i: int, config: input_pipeline.PipelineConfig, rng: np.random.Generator):
        """The network sample of instance ``i`` (or a :class:`Lost` with the reason)."""
        frame, inst = self.instance(i)
        input_pipeline.check_frame(frame)
        sample = input_pipeline.prepare_sample(
            frame,
            inst,
            self.model_vertices[inst.obj_id],
            self.index_of(inst.obj_id),
            inst.obj_id in self.symmetric_ids,
            config,
            rng,
        )
        if isinstance(sample, input_pipeline.Lost):
            sample = sample._replace(key=self.key(i))
        return sample

    def loader(
        self,
        config: input_pipeline.PipelineConfig,
        batch_size: int,
        seed: int = 0,
        position: int = 0,
        workers: int = 2,
        by_type: bool = False,
    ) -> Loader:
        """Training batches (see :class:`~ctxpose_jax.data.loader.Loader`); with
        ``by_type`` each batch holds only symmetric or only non-symmetric objects."""
        groups = None
        if by_type:
            groups = np.array([self.obj_id(i) in self.symmetric_ids for i in range(len(self))], np.int32)
        return Loader(
            lambda i, rng: self.sample(i, config, rng),
            len(self),
            batch_size,
            config,
            seed=seed,
            position=position,
            workers=workers,
            groups=groups,
        )

    def symmetry_arrays(self, max_sym_disc_step: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """``(O, S, 3, 3)`` and ``(O, S, 3)`` symmetry transformations per object index
        (metres), padded with identities to the largest ``S``; the identity alone for
        objects without known symmetries."""
        per_object = [
            symmetry.symmetry_transformations(self.symmetry_info.get(o, {}), max_sym_disc_step, 1e-3)
            for o in self.object_ids
        ]
        s = max(len(R) for R, _ in per_object)
        sym_R = np.tile(np.eye(3), (len(per_object), s, 1, 1))
        sym_t = np.zeros((len(per_object), s, 3))
        for k, (R, t) in enumerate(per_object):
            sym_R[k, : len(R)], sym_t[k, : len(t)] = R, t
        return sym_R.astype(np.float32), sym_t.astype(np.float32)

    def describe(self) -> str:
        names = ", ".join(f"{o}{'*' if o in self.symmetric_ids else ''}" for o in self.object_ids)
        return f"{type(self).__name__}: {len(self)} instances of objects {names} (* symmetric)"


def read_image(path, flags) -> np.ndarray:
    """``cv2.imread``, raising ``FileNotFoundError`` for a missing file and
    ``ValueError`` for one OpenCV cannot decode."""
    import cv2

    if not pathlib.Path(path).is_file():
        raise FileNotFoundError(f"{path}: missing image")
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"{path}: corrupt or not an image (OpenCV cannot decode it)")
    return image


def read_depth(path, depth_scale: float, size: tuple[int, int]) -> np.ndarray:
    """A depth image in metres, ``(H, W)`` float32 (0 = no measurement).

    Args:
      path: 16-bit PNG (or float TIFF) of depth in units of ``depth_scale`` mm.
      depth_scale: millimetres per stored unit (BOP's ``depth_scale``).
      size: ``(H, W)`` of the frame's colour image, which the depth must match.

    Raises ``ValueError`` naming the file for an 8-bit, multi-channel or
    wrongly sized image (an 8-bit depth would put every cloud metres off).
    """
    import cv2

    raw = read_image(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise ValueError(f"{path}: depth must be a one-channel image, got shape {raw.shape}")
    if raw.dtype not in (np.uint16, np.float32, np.float64):
        raise ValueError(f"{path}: depth must be 16-bit (or float), got {raw.dtype}")
    if raw.shape != tuple(size):
        raise ValueError(f"{path}: depth {raw.shape} and colour image {tuple(size)} differ in size")
    return raw.astype(np.float32) * np.float32(depth_scale * 1e-3)


def ensure_ids(ids: Sequence[int] | None, available: Sequence[int], what: str) -> list[int]:
    if ids is None:
        return sorted(available)
    unknown = sorted(set(ids) - set(available))
    if unknown:
        raise ValueError(f"unknown object ids {unknown} in {what}; available: {sorted(available)}")
    return list(ids)
