"""What the training loops share: resuming from the latest checkpoint, periodic checkpoints,
the metrics log, the time budget and the progress bar. A loop keeps only its own step::

    loop = TrainingLoop(workdir / "checkpoints", workdir / "metrics.jsonl", steps, ...)
    restored = loop.restore(state_tree)             # (tree, meta) of the latest checkpoint, or None
    for step in loop.steps(start_step, save):       # stops early when the time budget is spent
        ...                                         # the step itself: step is its number, from 1
        loop.record(step, {"loss": ...}, {"loss": "0.1234"})
        if loop.checkpoint_due(step):
            save(step)                              # the loop's own save, with loop.train_seconds in its meta
    train_seconds = loop.close()

``train_seconds`` counts the training time of every run of the same workdir (the resumed
checkpoint's, plus this run's since it began): what the time budget ``max_train_minutes``
limits, and what the reports quote. A run stopped by the budget saves a checkpoint at
its last step first (unless that step has one), so that a rerun with a larger budget
continues from there. The metrics log is truncated to the resumed step on resume
(:func:`ctxpose_jax.utils.files.open_step_log`), so that it never holds a step twice; with
``events_dir`` the records' numbers also go to TensorBoard event files (tensorboardX, the
``tensorboard`` extra), whose steps after the resumed one are dropped alike (``purge_step``).
"""

from __future__ import annotations

import json
import pathlib
import time
from collections.abc import Callable, Iterator

from tqdm import tqdm

from ctxpose_jax.io import checkpoints
from ctxpose_jax.utils import files

__all__ = ["TrainingLoop"]


class TrainingLoop:
    """The scaffold of one training run (see the module docstring).

    Args:
      checkpoint_dir: the latest-checkpoint directory (orbax, atomic).
      metrics_path: the JSON-lines metrics log, one record per step.
      steps: the planned steps.
      checkpoint_every: steps between checkpoints (the last step always has one).
      max_train_minutes: the time budget over every run of the workdir (0: none).
      progress: show a progress bar (its total follows the budget) and the loop's lines.
      desc: the progress bar's label.
      events_dir: where to write TensorBoard event files of the records (None: none).
    """

    def __init__(
        self,
        checkpoint_dir,
        metrics_path,
        steps: int,
        checkpoint_every: int,
        max_train_minutes: float = 0.0,
        progress: bool = True,
        desc: str = "training",
        events_dir=None,
    ):
        if checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
        if max_train_minutes < 0:
            raise ValueError(f"max_train_minutes must be >= 0 (0: no limit), got {max_train_minutes}")
        self.manager = checkpoints.training_manager(checkpoint_dir)
        self.metrics_path = pathlib.Path(metrics_path)
        self.total_steps, self.checkpoint_every = steps, checkpoint_every
        self.max_train_minutes, self.progress, self.desc = max_train_minutes, progress, desc
        self.resumed_seconds = 0.0
        self.stopped_by_budget = False
        self._log = self._bar = self._started = self._events = None
        self.events_dir = events_dir
        if events_dir is not None:
            try:
                import tensorboardX  # noqa: F401
            except ImportError as err:
                raise ImportError(
                    "TensorBoard event files need tensorboardX: pip install 'ctxpose-jax[tensorboard]'"
                ) from err
        self._start_step = self._step = 0

    def restore(self, like) -> tuple | None:
        """``(tree, meta)`` of the latest checkpoint, shaped like ``like``, or None; its
        ``meta["train_seconds"]`` becomes the time already trained."""
        restored = checkpoints.restore_state(self.manager, like)
        if restored is not None:
            self.resumed_seconds = float(restored[1].get("train_seconds", 0.0))
        return restored

    @property
    def train_seconds(self) -> float:
        """The training time of every run of the workdir so far."""
        running = time.perf_counter() - self._started if self._started is not None else 0.0
        return self.resumed_seconds + running

    def _out_of_time(self) -> bool:
        return bool(self.max_train_minutes) and self.train_seconds > 60 * self.max_train_minutes

    def steps(self, start_step: int, save: Callable[[int], None]) -> Iterator[int]:
        """The step numbers ``start_step + 1 .. steps``; before each, ends the run when the
        time budget is spent, saving with ``save(last step)`` first unless that step has a
        checkpoint (or none was taken)."""
        self._start_step = self._step = start_step
        self._log = files.open_step_log(self.metrics_path, start_step)
        self._bar = tqdm(total=self.total_steps, initial=start_step, desc=self.desc, unit="step",
                         disable=not self.progress)  # fmt: skip
        if self.events_dir is not None:
            from tensorboardX import SummaryWriter

            # A file of its own per resumed run: event files are named by the second they open in.
            self._events = SummaryWriter(
                str(self.events_dir), purge_step=start_step + 1, filename_suffix=f".from_step_{start_step}"
            )
        self._started = time.perf_counter()
        while self._step < self.total_steps:
            if self._out_of_time():
                self.stopped_by_budget = True
                print(f"stopping at step {self._step}: max_train_minutes {self.max_train_minutes} reached")
                if self._step > start_step and self.manager.latest_step() != self._step:
                    save(self._step)
                return
            yield self._step + 1
            self._step += 1

    def record(self, step: int, record: dict, postfix: dict | None = None) -> None:
        """Writes ``record`` (with ``"step"``) to the metrics log and moves the bar on, with
        ``postfix`` and, under a time budget, the minutes left; the bar's total becomes the
        step the budget will stop at, at this run's rate so far (the planned steps at most)."""
        self._log.write(json.dumps({"step": step, **record}) + "\n")
        self._log.flush()
        if self._events is not None:
            for name, value in record.items():
                values = value.items() if isinstance(value, dict) else [(None, value)]
                for part, number in values:
                    if isinstance(number, (int, float)) and not isinstance(number, bool):
                        self._events.add_scalar(name if part is None else f"{name}/{part}", number, step)
        postfix = dict(postfix or {})
        if self.max_train_minutes:
            left = 60 * self.max_train_minutes - self.train_seconds
            rate = (step - self._start_step) / max(time.perf_counter() - self._started, 1e-9)
            self._bar.total = min(self.total_steps, step + max(int(rate * left), 0))
            postfix["left"] = f"{max(left, 0) / 60:.1f} min"
        self._bar.set_postfix(postfix)
        self._bar.update()

    def write(self, line: str) -> None:
        """Prints ``line`` above the progress bar (when the loop shows progress)."""
        if self.progress:
            tqdm.write(line)

    def checkpoint_due(self, step: int) -> bool:
        """Whether ``step`` takes a periodic checkpoint (every ``checkpoint_every`` and the last)."""
        return step % self.checkpoint_every == 0 or step == self.total_steps

    def close(self) -> float:
        """Closes the bar and the log; returns :attr:`train_seconds`."""
        seconds = self.train_seconds
        if self._bar is not None:
            self._bar.close()
            self._log.close()
        if self._events is not None:
            self._events.close()
            self._events = None
        self._started = None
        self.resumed_seconds = seconds
        return seconds
