"""The tiny training run that the end-to-end tests share.

Both ``test_train.py`` and ``test_predict.py`` train with these settings on one
rendered dataset: ``conftest.py``'s session fixtures ``tiny_data_dir`` and
``tiny_pose_run`` (:data:`POSE_RUN`) train once for both, and the session's
persistent compilation cache compiles the programs once for all the training
subprocesses.
"""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = [
    "data.synth_train_scenes=2",
    "data.synth_val_scenes=1",
    "data.synth_test_scenes=1",
    "data.synth_frames_per_scene=2",
    "pipeline.crop_size=32",
    "pipeline.num_points=64",
    "pipeline.num_model_points=64",
    "optim.batch_size=4",
    "eval.every=6",
    "checkpoint_every=6",
    "optim.refine_start_fraction=0.5",
    "progress=False",
    "max_train_minutes=0.0",
    "eval.test_iterations=(0, 2)",
    "optim.learning_rate=0.001",
    "eval.test_icp_iterations=3",
    "eval.test_model_points=100",
]
# The shared pose run: the refiner starts at half the steps and the cosine
# schedule sets new learning rates every step.
POSE_RUN = ("optim.steps=12", "optim.lr_schedule=cosine")


def train_command(workdir, data_dir, *settings) -> list[str]:
    """``train.py`` on ``data_dir`` into ``workdir`` with :data:`TINY` and then
    ``settings`` (``PART.FIELD=VALUE`` overrides or bare flags such as ``--stage``)."""
    args = [sys.executable, str(ROOT / "train.py"), "--workdir", str(workdir), "--set", f"data.root={data_dir}"]
    for a in [*TINY, *settings]:
        args += ["--set", a] if "=" in a else [a]
    return args


def train(workdir, data_dir, *settings) -> subprocess.CompletedProcess:
    """Runs :func:`train_command` and checks that it succeeded."""
    run = subprocess.run(train_command(workdir, data_dir, *settings), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    return run
