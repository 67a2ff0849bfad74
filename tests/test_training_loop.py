"""The scaffold both training loops run on: metrics log, checkpoints, resume, time budget,
TensorBoard events."""

import json
import struct
import time

import jax.numpy as jnp
import numpy as np
import pytest

from ctxpose_jax.io import checkpoints
from ctxpose_jax.training.loop import TrainingLoop


def _events(directory) -> list[tuple[int, str, float]]:
    """``(step, tag, value)`` of the scalars in the TensorBoard event files under ``directory``
    (TFRecord framing: length, its CRC, the Event proto, its CRC)."""
    from tensorboardX.proto import event_pb2

    found = []
    for path in sorted(directory.rglob("events.out.tfevents.*")):
        data = path.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
            at += 12 + length + 4
            found += [(event.step, v.tag, v.simple_value) for v in event.summary.value]
    return found


def _run(tmp_path, steps, budget=0.0, pause=0.0, events=True):
    """A loop whose step adds 1 to a counter; returns ``(loop, state, saved steps)``."""
    loop = TrainingLoop(tmp_path / "checkpoints", tmp_path / "metrics.jsonl", steps, checkpoint_every=4,
                        max_train_minutes=budget, progress=False,
                        events_dir=tmp_path / "events" if events else None)  # fmt: skip
    state = {"step": jnp.zeros((), jnp.int32), "count": jnp.zeros(())}
    restored = loop.restore(state)
    if restored is not None:
        state = restored[0]
    saved = []

    def save(step):
        checkpoints.save_state(loop.manager, step, state, {"train_seconds": loop.train_seconds})
        saved.append(step)

    for step in loop.steps(int(state["step"]), save):
        state = {"step": state["step"] + 1, "count": state["count"] + 1}
        time.sleep(pause)
        loop.record(step, {"loss": 1.0 / step, "by_type": {"a": float(step)}}, {"loss": "x"})
        if loop.checkpoint_due(step):
            save(step)
    loop.close()
    return loop, state, saved


def test_the_loop_logs_each_step_once_checkpoints_and_resumes(tmp_path):
    loop, state, saved = _run(tmp_path, 6)
    assert saved == [4, 6] and int(state["count"]) == 6 and not loop.stopped_by_budget
    logged = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2, 3, 4, 5, 6] and logged[1]["loss"] == 0.5
    # A longer run resumes from step 6: the log and the events go on without a step twice.
    loop, state, saved = _run(tmp_path, 9)
    assert saved == [8, 9] and int(state["count"]) == 9 and loop.resumed_seconds > 0
    assert [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == list(
        range(1, 10)
    )
    losses = sorted((s, v) for s, tag, v in _events(tmp_path / "events") if tag == "loss")
    assert [s for s, _ in losses] == list(range(1, 10))
    np.testing.assert_allclose([v for _, v in losses], [1.0 / s for s in range(1, 10)], rtol=1e-6)
    assert (3, "by_type/a", 3.0) in _events(tmp_path / "events")


def test_the_time_budget_stops_saves_the_last_step_and_a_rerun_continues(tmp_path):
    loop, state, saved = _run(tmp_path, 20, budget=0.4 / 60, pause=0.15, events=False)
    stopped = int(state["count"])
    assert loop.stopped_by_budget and 1 < stopped < 20 and saved[-1] == stopped  # saved though not due
    assert loop.train_seconds >= 0.4
    loop, state, saved = _run(tmp_path, 20, budget=0.4 / 60, events=False)  # no time left: no step, no save
    assert loop.stopped_by_budget and int(state["count"]) == stopped and saved == []
    loop, state, saved = _run(tmp_path, 20, events=False)
    assert int(state["count"]) == 20 and not loop.stopped_by_budget


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="checkpoint_every must be >= 1"):
        TrainingLoop(tmp_path / "c", tmp_path / "m.jsonl", 10, checkpoint_every=0)
    with pytest.raises(ValueError, match="max_train_minutes must be >= 0"):
        TrainingLoop(tmp_path / "c", tmp_path / "m.jsonl", 10, checkpoint_every=1, max_train_minutes=-1)
