"""Experiment configurations: each module's ``get_config()`` (or ``get_config(variant)``)
returns a :class:`~ctxpose_jax.config.TrainConfig` that changes only what differs from the
defaults; its docstring holds the command and the result. :func:`load_config` finds one by
name (``python train.py --config NAME[:VARIANT]``) or by path."""

from __future__ import annotations

import importlib
import importlib.util
import pathlib

from ctxpose_jax import config as config_lib

__all__ = ["names", "load_config", "apply_variants", "workdir_name"]


def names() -> list[str]:
    """The names of the shipped configurations."""
    return sorted(p.stem for p in pathlib.Path(__file__).parent.glob("*.py") if p.stem != "__init__")


def load_config(name: str) -> config_lib.TrainConfig:
    """The TrainConfig of ``NAME`` (a shipped configuration, :func:`names`, or the path of a
    Python file with a ``get_config()``), or of ``NAME:ARG`` (that module's
    ``get_config(ARG)``: a named variant of the experiment)."""
    name, _, arg = name.partition(":")
    if name in names():
        module = importlib.import_module(f"ctxpose_jax.configs.{name}")
    else:
        path = pathlib.Path(name)
        if not path.is_file():
            raise ValueError(f"no config {name!r}: neither one of {names()} nor a file")
        spec = importlib.util.spec_from_file_location(f"ctxpose_jax_user_config_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module.get_config(arg) if arg else module.get_config()


def apply_variants(config: config_lib.TrainConfig, variant: str, variants: dict, name: str) -> config_lib.TrainConfig:
    """``config`` changed by each lever of ``variant`` (comma-separated names of ``variants``,
    each a function of the config), in order; an unknown lever names ``name``'s known ones."""
    for lever in filter(None, variant.split(",")):
        if lever not in variants:
            raise ValueError(f"unknown variant {lever!r} of {name}; known: {sorted(variants)}")
        config = variants[lever](config)
    return config


def workdir_name(name: str) -> str:
    """The workdir's name of ``NAME[:VARIANT]`` (``NAME_VARIANT``; a path's file stem as NAME)."""
    stem, _, variant = name.partition(":")
    return pathlib.Path(stem).stem + (f"_{variant}" if variant else "")
