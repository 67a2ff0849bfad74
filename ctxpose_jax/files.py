"""Files written so that a crash never leaves a half-written one (a low module:
it imports nothing of ctxpose-jax, so every layer can use it)."""

from __future__ import annotations

import json
import os
import pathlib
import tempfile

__all__ = ["write_json_atomically"]


def write_json_atomically(path, payload) -> None:
    """Writes JSON to a temporary file beside ``path``, then renames it over ``path``."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
