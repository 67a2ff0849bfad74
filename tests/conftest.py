"""Shared fixtures: the golden values of other implementations (``tests/data/golden``),
the real LineMOD-Occlusion frames of the read-only ``../shared`` folder (skipped when
absent, a failure when ``CTXPOSE_REQUIRE_SHARED=1``, as CI sets it), a small synthetic
dataset and the tiny pose training run of ``tiny_training.py``.

The suite compiles the same programs many times (each training run in a
subprocess, every ``jax.jit`` of a new partial), so it shares one persistent
XLA compilation cache for the session, in-process and in the subprocesses,
unless the caller has set ``JAX_COMPILATION_CACHE_DIR`` already. It keeps
compilations from 0.2 s on (JAX's default is 1 s, which left out most of the
tiny training run's programs), unless ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``
is set.

The suite's time is mostly XLA compiling small programs, so it compiles at XLA's
backend optimisation level 0 (LLVM's code generation without its optimisation
passes; XLA's own graph passes, fusion included, still run). On the project's
2-core AMD EPYC that halved the compile time of the tiny context-aware training
step (19 s -> 11 s) for 0.4 -> 0.6 s of running it. A caller whose ``XLA_FLAGS``
already sets ``--xla_backend_optimization_level`` keeps it (``=2`` tests the
code as users' default build compiles it).

The suite runs on up to 4 pytest-xdist workers (``addopts`` in ``pyproject.toml``;
``-n 0`` runs it in one process). Each test file stays on one worker, so module
fixtures are built once, and the files that use the tiny training run share one, so
it is trained once.
"""

import json
import os
import pathlib
import shutil
import tempfile

import numpy as np
import pytest
import tiny_training

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"
GOLDEN = pathlib.Path(__file__).resolve().parent / "data" / "golden"
_OWN_CACHE = None


def pytest_configure(config):
    global _OWN_CACHE
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _OWN_CACHE = tempfile.mkdtemp(prefix="ctxpose-test-xla-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
    )


def pytest_collection_modifyitems(items):
    for item in items:
        uses_tiny_run = "tiny_data_dir" in getattr(item, "fixturenames", ())
        item.add_marker(pytest.mark.xdist_group("tiny_training" if uses_tiny_run else item.path.name))
        if uses_tiny_run:  # its fixture trains in a subprocess
            item.add_marker(pytest.mark.slow)


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def _shared_path(*parts):
    path = SHARED.joinpath(*parts)
    if not path.exists():
        reason = f"{path} is absent (only the project's own checkout has ../shared)"
        if os.environ.get("CTXPOSE_REQUIRE_SHARED") == "1":
            pytest.fail(f"{reason}; CTXPOSE_REQUIRE_SHARED=1 makes it a failure")
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def bop_vectors():
    """Pose errors computed by the BOP toolkit (mm, pixels; ``tests/data/golden/README.md``)."""
    return dict(np.load(GOLDEN / "bop_pose_errors.npz"))


@pytest.fixture(scope="session")
def lmo_models_info():
    """The BOP ``models_info.json`` of the eight LineMOD-Occlusion evaluation models (mm)."""
    return json.loads((GOLDEN / "lmo_models_eval_info.json").read_text())


@pytest.fixture(scope="session")
def lmo_gt_dataset(tmp_path_factory, lmo_models_info):
    """A BOP dataset with the ground truth of the real LineMOD-Occlusion frame (scene 2, image 3,
    eight objects; ``tests/data/golden/lmo_test``) and the real ``models_info.json``, each model a
    box of its object's extents (mm, centred): enough to score estimates against the real poses."""
    import trimesh

    root = tmp_path_factory.mktemp("lmo_gt")
    shutil.copytree(GOLDEN / "lmo_test", root / "test")
    models = root / "models_eval"
    models.mkdir()
    (models / "models_info.json").write_text(json.dumps(lmo_models_info))
    for key, info in lmo_models_info.items():
        box = trimesh.creation.box(extents=[info["size_x"], info["size_y"], info["size_z"]])
        box.export(models / f"obj_{int(key):06d}.ply")
    return root


@pytest.fixture(scope="session")
def parity_vectors():
    """Outputs of the reference DenseFusion networks and losses (``tests/data/golden/README.md``)."""
    return dict(np.load(GOLDEN / "densefusion_parity.npz"))


@pytest.fixture(scope="session")
def lmo_path():
    return _shared_path("data", "lmo")


def seeded_state_dict(entries):
    """Reference weights by the seeded rule the golden DenseFusion outputs were computed with:
    PReLU slopes 0.25, biases ``N(0, 0.05^2)``, other tensors ``N(0, 1 / fan_in)``, each from
    ``numpy.random.default_rng(crc32(name))``, float32."""
    import zlib

    state = {}
    for name, shape in entries:
        rng = np.random.default_rng(zlib.crc32(name.encode()))
        shape = tuple(shape)
        if shape == (1,):
            value = np.full(shape, 0.25)
        elif len(shape) == 1:
            value = rng.standard_normal(shape) * 0.05
        else:
            value = rng.standard_normal(shape) * np.sqrt(1.0 / np.prod(shape[1:]))
        state[name] = value.astype(np.float32)
    return state


@pytest.fixture(scope="session")
def reference_weights():
    """``(PoseNet state dict, PoseRefineNet state dict)`` by the seeded rule."""
    keys = json.loads((GOLDEN / "densefusion_keys.json").read_text())
    return seeded_state_dict(keys["PoseNet"]), seeded_state_dict(keys["PoseRefineNet"])


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """A small synthetic BOP dataset: 2 scenes x 3 frames of the built-in objects."""
    from ctxpose_jax.synth import writer
    from ctxpose_jax.synth.scenes import SceneConfig

    out = tmp_path_factory.mktemp("synthetic")
    writer.generate(
        out,
        writer.GenerationConfig(scenes=2, frames_per_scene=3, seed=11, scene=SceneConfig(min_objects=4, max_objects=5)),
        workers=1,
        progress=False,
    )
    return out


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory):
    """The synthetic data of the tiny training runs (rendered by the first of them)."""
    return tmp_path_factory.mktemp("tiny_data")


@pytest.fixture(scope="session")
def tiny_pose_run(tmp_path_factory, tiny_data_dir):
    """The workdir of :data:`tiny_training.POSE_RUN` on ``tiny_data_dir``; copy it before writing to it."""
    workdir = tmp_path_factory.mktemp("tiny_pose_run")
    tiny_training.train(workdir, tiny_data_dir, *tiny_training.POSE_RUN)
    return workdir
