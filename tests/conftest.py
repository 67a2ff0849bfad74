"""Shared fixtures: the read-only ``../shared`` material, skipped when absent."""

import pathlib

import numpy as np
import pytest

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"


def _shared_path(*parts):
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent (only the project's own checkout has ../shared)")
    return path


@pytest.fixture(scope="session")
def bop_vectors():
    """Pose errors computed by the BOP toolkit (mm, pixels)."""
    return dict(np.load(_shared_path("vectors", "bop_pose_errors.npz")))


@pytest.fixture(scope="session")
def parity_vectors():
    """Outputs of the reference DenseFusion networks and losses."""
    return dict(np.load(_shared_path("vectors", "densefusion_parity.npz")))


@pytest.fixture(scope="session")
def lmo_path():
    return _shared_path("data", "lmo")
