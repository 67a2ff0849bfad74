"""Readers of datasets on disk (BOP format)."""

from ctxpose_jax.datasets import bop

__all__ = ["bop"]
