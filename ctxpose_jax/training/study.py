"""Studies: named configurations trained and scored alike, one table.

A study is a list of configuration names, ``NAME[:VARIANT]`` as
:func:`ctxpose_jax.configs.load_config` reads them (a variant is its own named
configuration: ``lmo8_synth:densefusion``, ``lmo8_synth_pretrained:background,photometric``).
Each one trains into ``WORKDIR/NAME_VARIANT``, the workdir ``train.py --config NAME:VARIANT``
uses, as that command does (resuming an interrupted run; a run whose results are
there for the same configuration is not trained again), then is scored on:

* its own held-out split, as the training scored it (pose stage: ADD(-S) < 0.1 d after
  the config's refinement iterations and ICP; segmenter stage: mean IoU, detection
  rate and mask AP);
* optionally a dataset the user gives (``real``): the segmenter stage scores the
  segmenter on that split with
  :func:`~ctxpose_jax.evaluation.segmentation_accuracy.score_segmenter` (no depth needed),
  the pose stage the trained model with the ground-truth masks
  (:func:`~ctxpose_jax.evaluation.predictor_accuracy.evaluate_predictor`).

The rows and the machine they ran on go to ``OUT/study.json`` and ``OUT/study.md``
(the command: ``ctxpose-study``, :mod:`ctxpose_jax.cli.study`).
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Sequence
from typing import NamedTuple

from ctxpose_jax import config as config_lib
from ctxpose_jax import configs
from ctxpose_jax.config import TrainConfig
from ctxpose_jax.data import readers
from ctxpose_jax.evaluation import predictor_accuracy, segmentation_accuracy
from ctxpose_jax.evaluation.tables import percent
from ctxpose_jax.training import train_pose, train_segmenter
from ctxpose_jax.utils import files, machine

__all__ = ["STAGES", "StudyRow", "workdir_of", "run_study", "study_table", "write_study"]

STAGES = ("pose", "segmenter")


class StudyRow(NamedTuple):
    name: str  #: the configuration, NAME[:VARIANT]
    workdir: str  #: where it trained
    train_minutes: float  #: its training's own measure of the time it trained
    held_out: dict  #: scores on its own held-out split (see :func:`_held_out`)
    real: dict | None  #: scores on the given dataset, or None


def workdir_of(root, name: str) -> pathlib.Path:
    """``ROOT/NAME_VARIANT`` (:func:`ctxpose_jax.configs.workdir_name`): train.py's default workdir."""
    return pathlib.Path(root) / configs.workdir_name(name)


def _finished(workdir: pathlib.Path, stage: str, config: TrainConfig) -> dict | None:
    """The results of a finished run of ``config`` in ``workdir``, or None."""
    config_file, results_file = (
        ("config.json", "results.json") if stage == "pose" else ("segmenter_config.json", "segmenter_results.json")
    )
    if not (workdir / results_file).is_file() or not (workdir / config_file).is_file():
        return None
    if json.loads((workdir / config_file).read_text()) != json.loads(json.dumps(config_lib.to_dict(config))):
        return None
    return json.loads((workdir / results_file).read_text())


def _held_out(stage: str, results: dict) -> dict:
    if stage == "pose":
        final = results["final_stage"]
        return {"stage": final, "add_accuracy": results["mean"][final]}
    return {
        "iou": results["mean"]["iou"],
        "detection_rate": results["mean"]["detection_rate"],
        "mask_ap": (results.get("mask_ap") or {}).get("ap"),
    }


def _real(stage: str, workdir: pathlib.Path, real, split: str, progress: bool) -> dict:
    if stage == "segmenter":
        results = segmentation_accuracy.score_segmenter(workdir, real, split, pictures=0, progress=progress)
        return {
            "iou": results["mean"]["iou"],
            "detection_rate": results["mean"]["detection_rate"],
            "mask_ap": results["mask_ap"]["ap"],
        }
    from ctxpose_jax.inference.predictor import Predictor

    predictor = Predictor.load(workdir)
    dataset = readers.open_dataset(real, split, object_ids=predictor.object_ids, render_missing_masks=True)
    results = predictor_accuracy.evaluate_predictor(predictor, dataset, (0, 2), masks="gt", progress=progress)
    return {"stage": "2", "add_accuracy": results["mean"]["2"]["add_accuracy"]}


def run_study(
    names: Sequence[str],
    stage: str,
    root="workdir",
    real=None,
    split: str = "test",
    overrides: Sequence[str] = (),
    progress: bool = True,
) -> list[StudyRow]:
    """Trains (or finds trained) and scores every configuration of ``names`` at ``stage``
    (``"pose"`` or ``"segmenter"``), in order. ``overrides`` are ``PART.FIELD=VALUE``
    applied to every one alike; ``real`` is the root of a dataset scored on its split
    ``split`` (None: the held-out scores only)."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"a study lists each configuration once, got {list(names)}")
    rows = []
    for name in names:
        config = configs.load_config(name)
        for assignment in overrides:
            config = config_lib.parse_override(config, assignment)
        config = config._replace(progress=progress)
        workdir = workdir_of(root, name)
        results = _finished(workdir, stage, config)
        if results is None:
            train = train_pose.train_and_evaluate if stage == "pose" else train_segmenter.train_and_evaluate_segmenter
            results = train(config, workdir)
        rows.append(
            StudyRow(
                name=name,
                workdir=str(workdir),
                train_minutes=results["train_seconds"] / 60,
                held_out=_held_out(stage, results),
                real=_real(stage, workdir, real, split, progress) if real is not None else None,
            )
        )
    return rows


def study_table(rows: Sequence[StudyRow], stage: str, real_name: str | None = None) -> str:
    """The rows as a Markdown table (scores in %)."""
    scores = ("add_accuracy",) if stage == "pose" else ("iou", "detection_rate", "mask_ap")
    titles = {"add_accuracy": "ADD(-S) < 0.1 d", "iou": "IoU", "detection_rate": "detection", "mask_ap": "mask AP"}
    parts = [("held_out", "held-out")] + ([("real", real_name or "given data")] if any(r.real for r in rows) else [])
    header = ["configuration", "training (min)"] + [f"{where}: {titles[s]}" for _, where in parts for s in scores]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for row in rows:
        cells = [f"`{row.name}`", f"{row.train_minutes:.1f}"]
        for part, _ in parts:
            values = getattr(row, part) or {}
            cells += [percent(values.get(s)) for s in scores]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_study(out, rows: Sequence[StudyRow], stage: str, real=None, split: str | None = None) -> None:
    """``OUT/study.json`` (rows, stage, dataset, machine) and ``OUT/study.md`` (the table)."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    real_name = f"{os.path.basename(os.path.normpath(str(real)))}/{split}" if real is not None else None
    files.write_json_atomically(
        out / "study.json",
        {
            "stage": stage,
            "real": None if real is None else {"dataset": str(real), "split": split},
            "machine": machine.describe(),
            "rows": [row._asdict() for row in rows],
        },
    )
    files.write_text_atomically(out / "study.md", study_table(rows, stage, real_name))
