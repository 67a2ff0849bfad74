"""PyTorch ``.pth`` state dicts read into NumPy arrays, without PyTorch.

Both containers ``torch.save`` writes are read: the zip archive (``data.pkl`` and one
raw file per storage, PyTorch >= 1.6) and the legacy stream (magic number, protocol,
system information, the pickle, the storage keys, then each storage's element count and
raw bytes). The pickle is read by a restricted unpickler that builds only ordered dicts,
tensors and storages of the numeric types below: any other global in the file (the way a
pickle runs code) is refused with :class:`PthFormatError`, so reading an untrusted file
executes nothing of it.
"""

from __future__ import annotations

import collections
import io
import pathlib
import pickle
import struct
import zipfile

import numpy as np

__all__ = ["PthFormatError", "read_state_dict"]

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C

_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class PthFormatError(ValueError):
    """A ``.pth`` file that is not a state dict of plain tensors (names the file and what is wrong)."""


class _StorageType:
    def __init__(self, name: str):
        self.dtype = np.dtype(_STORAGE_DTYPES[name])


class _Storage:
    """A storage's dtype and key; its elements are filled in once the raw bytes are read."""

    def __init__(self, storage_type: _StorageType, key: str, numel: int):
        self.dtype, self.key, self.numel = storage_type.dtype, key, numel
        self.array: np.ndarray | None = None


class _Tensor:
    """A view of a storage (offset, size and stride in elements), made an array at the end."""

    def __init__(self, storage: _Storage, offset: int, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, int(offset), tuple(size), tuple(stride)

    def to_numpy(self, path) -> np.ndarray:
        data = self.storage.array
        if data is None:
            raise PthFormatError(f"{path}: storage {self.storage.key!r} has no data")
        if not self.size:
            return data[self.offset].copy()
        end = self.offset + 1 + sum((n - 1) * s for n, s in zip(self.size, self.stride, strict=True))
        if self.offset < 0 or end > data.size or min(self.stride) < 0:
            raise PthFormatError(f"{path}: a tensor of size {self.size} lies outside its storage {self.storage.key!r}")
        item = data.itemsize
        view = np.lib.stride_tricks.as_strided(
            data[self.offset :], shape=self.size, strides=[s * item for s in self.stride], writeable=False
        )
        return np.array(view)


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, _Storage):
        raise pickle.UnpicklingError("a tensor without a storage")
    return _Tensor(storage, offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, storages: dict):
        super().__init__(file)
        self.storages = storages

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if (module, name) == ("torch._utils", "_rebuild_parameter"):
            return _rebuild_parameter
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"refusing global {module}.{name} (only tensors and ordered dicts are read)")

    def persistent_load(self, pid):
        # ("storage", type, key, location, numel), and in the legacy stream a view (None for a whole storage).
        if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r:.80}")
        if len(pid) == 6 and pid[5] is not None:
            raise pickle.UnpicklingError("storage views of the legacy format are not read")
        _, storage_type, key, _location, numel = pid[:5]
        if not isinstance(storage_type, _StorageType):
            raise pickle.UnpicklingError(f"storage {key!r} of an unknown type")
        key = str(key)
        if key not in self.storages:
            self.storages[key] = _Storage(storage_type, key, int(numel))
        return self.storages[key]


def _load_pickle(data: bytes, storages: dict, path):
    try:
        return _Unpickler(io.BytesIO(data), storages).load()
    except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise PthFormatError(f"{path}: not a state dict of plain tensors ({err})") from err


def _read_zip(path: pathlib.Path, archive: zipfile.ZipFile):
    names = archive.namelist()
    pickles = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
    if len(pickles) != 1:
        raise PthFormatError(f"{path}: a zip without exactly one data.pkl ({len(pickles)} found)")
    prefix = pickles[0][: -len("data.pkl")]
    storages: dict = {}
    state = _load_pickle(archive.read(pickles[0]), storages, path)
    for key, storage in storages.items():
        name = f"{prefix}data/{key}"
        if name not in names:
            raise PthFormatError(f"{path}: storage file {name} is missing")
        raw = archive.read(name)
        if len(raw) != storage.numel * storage.dtype.itemsize:
            raise PthFormatError(f"{path}: storage {key} has {len(raw)} bytes, expected {storage.numel} elements")
        storage.array = np.frombuffer(raw, dtype=storage.dtype.newbyteorder("<"))
    return state


def _read_legacy(path: pathlib.Path, data: bytes):
    stream = io.BytesIO(data)
    header = []
    for _ in range(3):  # magic number, protocol version, system information: plain values
        try:
            header.append(_SafeHeader(stream).load())
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError) as err:
            raise PthFormatError(f"{path}: not a PyTorch file ({err})") from err
    if header[0] != _LEGACY_MAGIC:
        raise PthFormatError(f"{path}: not a PyTorch file (no zip archive and no legacy magic number)")
    info = header[2]
    if not isinstance(info, dict) or not info.get("little_endian", False):
        raise PthFormatError(f"{path}: only little-endian files are read")
    storages: dict = {}
    unpickler = _Unpickler(stream, storages)
    try:
        state = unpickler.load()
        keys = _SafeHeader(stream).load()
    except (pickle.UnpicklingError, EOFError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise PthFormatError(f"{path}: not a state dict of plain tensors ({err})") from err
    for key in keys:
        storage = storages.get(str(key))
        if storage is None:
            raise PthFormatError(f"{path}: data for storage {key!r}, which no tensor uses")
        count_bytes = stream.read(8)
        if len(count_bytes) != 8:
            raise PthFormatError(f"{path}: truncated before storage {key}")
        (count,) = struct.unpack("<q", count_bytes)
        raw = stream.read(count * storage.dtype.itemsize)
        if len(raw) != count * storage.dtype.itemsize or count < storage.numel:
            raise PthFormatError(f"{path}: storage {key} is truncated")
        storage.array = np.frombuffer(raw, dtype=storage.dtype.newbyteorder("<"))
    return state


class _SafeHeader(pickle.Unpickler):
    """Plain values only (numbers, strings, lists, dicts): the legacy header and key list."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"refusing global {module}.{name} in the file's header")


def read_state_dict(path) -> dict[str, np.ndarray]:
    """The tensors of a PyTorch state dict file as ``{name: array}`` (NumPy, the stored dtype).

    Raises:
      PthFormatError: the file is missing, not a PyTorch file, or holds anything but a
        (possibly nested) dict of tensors: the message names the file and the problem.
    """
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise PthFormatError(f"{path}: cannot read ({err.strerror or err})") from err
    if zipfile.is_zipfile(io.BytesIO(data)):
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            state = _read_zip(path, archive)
    else:
        state = _read_legacy(path, data)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise PthFormatError(f"{path}: holds a {type(state).__name__}, not a state dict")
    out = {}
    for name, value in state.items():
        if not isinstance(value, _Tensor):
            raise PthFormatError(f"{path}: entry {name!r} is a {type(value).__name__}, not a tensor")
        out[str(name)] = value.to_numpy(path)
    return out
