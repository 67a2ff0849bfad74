"""Checkpoints: training states to resume from, and trained models to use.

Training states (:func:`training_manager`, :func:`save_state`,
:func:`restore_state`): an orbax ``CheckpointManager`` directory per kind
(``latest``, ``best``), each step holding the state tree and a JSON of the
host-side bookkeeping (curriculum, loader position, history); orbax writes each
step atomically.

A model directory holds ``params/`` (an orbax-checkpoint, written to a temporary
name and renamed when complete, so a crash never leaves a half-written one) and
``model.json`` (the :class:`~ctxpose_jax.models.ModelConfig` and free-form
metadata such as the image normalisation the model expects), also written
atomically. A segmenter directory is the same with ``segmenter.json``. Its
floating-point parameters are stored in float32 or, for a released model, in
float16 (``storage_dtype``: half the size); they are float32 once loaded.
"""

from __future__ import annotations

import json
import pathlib
import shutil
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from ctxpose_jax.models import ModelConfig
from ctxpose_jax.segmentation.semantic import SegmenterConfig, loaded_params, stored_params
from ctxpose_jax.utils.files import write_bytes_atomically, write_json_atomically

__all__ = [
    "ModelMetadata",
    "SegmenterMetadata",
    "model_directories",
    "segmenter_directory",
    "replace_directory",
    "training_manager",
    "save_state",
    "restore_state",
    "save_model",
    "load_model",
    "export_model",
    "MODEL_POINTS_FILE",
    "save_model_points",
    "load_model_points",
    "save_segmenter",
    "load_segmenter",
    "export_segmenter",
    "STORAGE_DTYPES",
]

FORMAT_VERSION = 1
#: How a model directory may store its floating-point parameters.
STORAGE_DTYPES = ("float32", "float16")


def _stored(params, storage_dtype: str):
    """``params`` as NumPy arrays, floating leaves in ``storage_dtype``; a value that
    float16 cannot hold is an error naming its parameter."""
    if storage_dtype not in STORAGE_DTYPES:
        raise ValueError(f"storage_dtype must be one of {STORAGE_DTYPES}, got {storage_dtype!r}")

    def cast(path, leaf):
        leaf = np.asarray(leaf)
        if not np.issubdtype(leaf.dtype, np.floating):
            return leaf
        with np.errstate(over="ignore"):  # reported below, naming the parameter
            stored = leaf.astype(storage_dtype)
        if not np.all(np.isfinite(stored[np.isfinite(leaf)])):
            name = jax.tree_util.keystr(path)
            raise ValueError(f"parameter {name} has values beyond {storage_dtype}'s range; store it as float32")
        return stored

    return jax.tree_util.tree_map_with_path(cast, params)


def _as_float32(params):
    return jax.tree.map(lambda a: a.astype(np.float32) if np.issubdtype(a.dtype, np.floating) else a, params)


def training_manager(path, max_to_keep: int = 1) -> ocp.CheckpointManager:
    """The checkpoint manager of training states under ``path`` (created), keeping
    the last ``max_to_keep`` steps."""
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(pathlib.Path(path).resolve(), options=options)


#: Layout of saved training states (bumped when the state tree changes, e.g. the
#: optimiser's): an older checkpoint is refused with a clear error, not half-read.
STATE_FORMAT = 2


def save_state(manager: ocp.CheckpointManager, step: int, state: dict, meta: dict) -> None:
    """Saves the ``state`` tree and the JSON-serialisable ``meta`` as ``step`` (waits until written)."""
    meta = dict(meta, state_format=STATE_FORMAT)
    manager.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
    )
    manager.wait_until_finished()


def restore_state(manager: ocp.CheckpointManager, like: dict, step: int | None = None):
    """``(state, meta)`` of ``step`` (default: the latest), shaped like the tree
    ``like``; None when the manager holds no checkpoint."""
    step = manager.latest_step() if step is None else step
    if step is None:
        return None
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    if meta.get("state_format") != STATE_FORMAT:
        raise ValueError(
            f"{manager.directory}: step {step} is a training state of format {meta.get('state_format', 1)}, "
            f"this ctxpose-jax reads format {STATE_FORMAT} (an older version wrote it); train in a new workdir"
        )
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    restored = manager.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
    )
    return restored["state"], restored["meta"]


def model_directories(checkpoint) -> tuple[pathlib.Path, pathlib.Path | None]:
    """``(model directory, segmenter directory or None)`` of ``checkpoint``: a model directory
    (``model.json``) or a training workdir (``model/``), the segmenter beside or inside it."""
    root = pathlib.Path(checkpoint)
    if (root / "model.json").is_file():
        model_dir = root
    elif (root / "model" / "model.json").is_file():
        model_dir = root / "model"
    else:
        raise FileNotFoundError(f"{root}: neither a model directory (model.json) nor a training workdir (model/)")
    for candidate in (root / "segmenter", model_dir.parent / "segmenter"):
        if (candidate / "segmenter.json").is_file():
            return model_dir, candidate
    return model_dir, None


def segmenter_directory(checkpoint) -> pathlib.Path:
    """The segmenter directory of ``checkpoint``: itself (``segmenter.json``), or a training
    workdir's or model directory's ``segmenter/``."""
    root = pathlib.Path(checkpoint)
    seg_dir = root if (root / "segmenter.json").is_file() else root / "segmenter"
    if not (seg_dir / "segmenter.json").is_file():
        raise ValueError(f"{checkpoint}: no segmenter/ (train one with train.py --stage segmenter)")
    return seg_dir


def replace_directory(directory, save_fn, *args) -> pathlib.Path:
    """``save_fn(staging, *args)`` writes beside ``directory``, then the result is swapped in: a
    rerun replaces the directory, and a crash leaves the old one (or none), never half of one."""
    directory = pathlib.Path(directory)
    staging = directory.with_name(f".{directory.name}.new")
    shutil.rmtree(staging, ignore_errors=True)
    save_fn(staging, *args)
    shutil.rmtree(directory, ignore_errors=True)
    staging.rename(directory)
    return directory


class ModelMetadata(NamedTuple):
    """What a pose-model directory records besides its networks (``model.json``'s
    ``metadata``): the objects and the inputs the networks expect."""

    object_ids: tuple = ()  #: the training data's object ids, in the networks' class order
    symmetric_ids: tuple = ()  #: those of them treated as symmetric
    diameters: dict = {}  #: obj id -> diameter in metres
    extents: dict = {}  #: obj id -> the model's box (``visualization.box_extents``, metres; for overlays)
    crop_size: int = 0  #: the square colour crop's side in pixels (0: not recorded)
    num_points: int = 0  #: observed points per object (0: not recorded)
    image_normalisation: str = "imagenet"  #: "imagenet" (0..1 values) or "reference" (DenseFusion's 0..255)
    source: dict = {}  #: provenance, e.g. the files of a converted reference checkpoint
    object_names: dict = {}  #: obj id -> name, for overlays and messages (empty: not recorded)

    def to_json(self) -> dict:
        """The JSON object ``model.json`` stores (object ids as keys become strings)."""
        return {
            "object_ids": [int(o) for o in self.object_ids],
            "symmetric_ids": sorted(int(o) for o in self.symmetric_ids),
            "diameters": {str(k): float(v) for k, v in self.diameters.items()},
            "extents": {str(k): np.asarray(v, np.float64).tolist() for k, v in self.extents.items()},
            "crop_size": int(self.crop_size),
            "num_points": int(self.num_points),
            "image_normalisation": self.image_normalisation,
            **({"object_names": {str(k): str(v) for k, v in self.object_names.items()}} if self.object_names else {}),
            **self.source,
        }

    @classmethod
    def from_json(cls, data: dict, where="model.json") -> ModelMetadata:
        """The inverse of :meth:`to_json`; keys it does not know go to ``source``. A malformed
        field raises ``ValueError`` naming ``where`` and the field."""
        known = set(cls._fields) - {"source"}
        try:
            return cls(
                object_ids=tuple(int(o) for o in data.get("object_ids", ())),
                symmetric_ids=tuple(int(o) for o in data.get("symmetric_ids", ())),
                diameters={int(k): float(v) for k, v in data.get("diameters", {}).items()},
                extents={int(k): np.asarray(v, np.float64) for k, v in data.get("extents", {}).items()},
                crop_size=int(data.get("crop_size", 0)),
                num_points=int(data.get("num_points", 0)),
                image_normalisation=str(data.get("image_normalisation", "imagenet")),
                object_names={int(k): str(v) for k, v in data.get("object_names", {}).items()},
                source={k: v for k, v in data.items() if k not in known},
            )
        except (TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"{where}: field 'metadata' is malformed ({err})") from err


class SegmenterMetadata(NamedTuple):
    """What a segmenter directory records besides its network (``segmenter.json``'s
    ``metadata``)."""

    object_ids: tuple = ()  #: the training data's object ids: class k + 1 is object_ids[k]
    image_size: tuple = ()  #: (H, W) of the training frames (empty: not recorded)
    step: int = 0  #: the training step it was exported at (0: not recorded)

    def to_json(self) -> dict:
        return {"object_ids": [int(o) for o in self.object_ids], "image_size": [int(v) for v in self.image_size],
                "step": int(self.step)}  # fmt: skip

    @classmethod
    def from_json(cls, data: dict, where="segmenter.json") -> SegmenterMetadata:
        """The inverse of :meth:`to_json`; a malformed field raises ``ValueError`` naming
        ``where`` and the field."""
        try:
            return cls(
                object_ids=tuple(int(o) for o in data.get("object_ids", ())),
                image_size=tuple(int(v) for v in data.get("image_size", ())),
                step=int(data.get("step", 0)),
            )
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: field 'metadata' is malformed ({err})") from err


def _save(directory, info_name: str, config, params, metadata, storage_dtype: str = "float32") -> pathlib.Path:
    stored = _stored(params, storage_dtype)
    directory = pathlib.Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / info_name).exists() or (directory / "params").exists():
        raise FileExistsError(f"{directory} already holds a model; choose another directory")
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory / "params", stored)
    checkpointer.wait_until_finished()
    write_json_atomically(
        directory / info_name,
        {
            "format_version": FORMAT_VERSION,
            "storage_dtype": storage_dtype,
            "config": config._asdict(),
            "metadata": metadata.to_json(),
        },
    )
    return directory


def _load(directory, info_name: str, config_type):
    directory = pathlib.Path(directory).resolve()
    info_path = directory / info_name
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not found (is {directory} a ctxpose-jax model directory?)")
    info = json.loads(info_path.read_text())
    if info.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{info_path}: format_version {info.get('format_version')!r}, expected {FORMAT_VERSION}")
    try:
        config = config_type(**info["config"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"{info_path}: field 'config' is malformed ({err})") from err
    params = _as_float32(ocp.StandardCheckpointer().restore(directory / "params"))
    return config, params, info.get("metadata", {})


def save_model(
    directory, config: ModelConfig, params, metadata: ModelMetadata = ModelMetadata(), storage_dtype: str = "float32",
    model_points: dict | None = None,
) -> pathlib.Path:  # fmt: skip
    """Writes pose-model ``params`` and ``config`` to ``directory`` (created; must not
    hold a model), the parameters stored in ``storage_dtype`` (:data:`STORAGE_DTYPES`), and
    ``model_points`` (:func:`save_model_points`) if given."""
    path = _save(directory, "model.json", config, params, metadata, storage_dtype)
    if model_points is not None:
        save_model_points(directory, model_points)
    return path


def export_model(
    directory, config: ModelConfig, params, metadata: ModelMetadata = ModelMetadata(), storage_dtype: str = "float32",
    model_points: dict | None = None,
) -> pathlib.Path:  # fmt: skip
    """:func:`save_model` to ``directory``, replacing the model it may hold."""
    return replace_directory(directory, save_model, config, params, metadata, storage_dtype, model_points)


def load_model(directory) -> tuple[ModelConfig, Any, ModelMetadata]:
    """Reads a pose-model directory: ``(config, params, metadata)``."""
    config, params, metadata = _load(directory, "model.json", ModelConfig)
    return config, params, ModelMetadata.from_json(metadata, pathlib.Path(directory) / "model.json")


#: the file of a model directory that holds points of each object's model surface (metres)
MODEL_POINTS_FILE = "model_points.npz"


def save_model_points(directory, points: dict) -> pathlib.Path:
    """Writes ``{obj_id: (M, 3)}`` model-frame points (metres, one ``M`` for every object) beside
    a model as :data:`MODEL_POINTS_FILE`, so that ICP and the verification of poses need no
    model files; atomically."""
    shapes = {np.shape(v) for v in points.values()}
    if not points or len(shapes) != 1 or len(next(iter(shapes))) != 2 or next(iter(shapes))[1] != 3:
        raise ValueError(f"model points must be (M, 3) arrays of one M for every object, got {sorted(shapes)}")
    path = pathlib.Path(directory) / MODEL_POINTS_FILE
    arrays = {f"obj_{int(o)}": np.asarray(v, np.float32) for o, v in points.items()}
    write_bytes_atomically(path, lambda f: np.savez_compressed(f, **arrays))
    return path


def load_model_points(directory) -> dict | None:
    """The ``{obj_id: (M, 3)}`` points of :func:`save_model_points` in ``directory``, or None."""
    path = pathlib.Path(directory) / MODEL_POINTS_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            return {int(k[4:]): data[k].astype(np.float32) for k in data.files if k.startswith("obj_")}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the model points ({err})") from err


def save_segmenter(
    directory, config, params, metadata: SegmenterMetadata = SegmenterMetadata(), storage_dtype: str = "float32"
) -> pathlib.Path:
    """Writes a segmenter (:class:`~ctxpose_jax.segmentation.semantic.SegmenterConfig`) to
    ``directory``, the parameters stored in ``storage_dtype``; a pretrained backbone's
    parameters only where training changed them (the rest come from its package)."""
    return _save(directory, "segmenter.json", config, stored_params(config, params), metadata, storage_dtype)


def export_segmenter(
    directory, config, params, metadata: SegmenterMetadata = SegmenterMetadata(), storage_dtype: str = "float32"
) -> pathlib.Path:
    """:func:`save_segmenter` to ``directory``, replacing the segmenter it may hold."""
    return replace_directory(directory, save_segmenter, config, params, metadata, storage_dtype)


def load_segmenter(directory) -> tuple[SegmenterConfig, Any, SegmenterMetadata]:
    """Reads a segmenter directory: ``(config, params, metadata)``."""
    config, params, metadata = _load(directory, "segmenter.json", SegmenterConfig)
    config = config._replace(widths=tuple(config.widths))
    where = pathlib.Path(directory) / "segmenter.json"
    return config, loaded_params(config, params), SegmenterMetadata.from_json(metadata, where)
