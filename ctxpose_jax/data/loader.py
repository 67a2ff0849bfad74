"""Training batches of a dataset: :class:`Loader`, deterministic and resumable, prepared ahead in
background threads from the samples :func:`ctxpose_jax.data.input_pipeline.prepare_sample` makes."""

from __future__ import annotations

import collections
import concurrent.futures
import threading
from collections.abc import Callable, Iterator

import numpy as np

from ctxpose_jax.data.input_pipeline import Batch, Lost, PipelineConfig, stack_samples

__all__ = ["Loader"]


class Loader:
    """Deterministic, resumable batches prepared ahead in background threads.

    The sample stream visits the dataset's instances in a fresh permutation each
    epoch (``numpy.random.default_rng([seed, epoch])``), and sample ``g`` of the
    stream draws its randomness from ``default_rng([seed, g])``: the batches
    depend only on ``seed`` and the stream position, not on the number of
    threads, so :attr:`position` is all a checkpoint needs to resume exactly.

    Training batches skip lost samples (they are counted in :attr:`lost`, by
    kind, and :attr:`lost_instances` maps the key of each lost instance to its
    kind; a whole epoch of them raises ``RuntimeError``); use ``dataset.sample(i, ...)``
    directly to score every instance.

    With ``groups`` (one integer per instance, e.g. its object type), every batch
    holds instances of one group only: each epoch permutes each group, cuts it
    into batches (the last one filled up with the group's first instances) and
    shuffles the batches. A lost sample then stays in its batch as an invalid row
    (``valid`` False), so that the batch keeps one group; the networks run such a
    batch through one head at once instead of sample by sample.

    Args:
      load: ``load(i, rng) -> Sample | Lost`` for instance ``i``.
      size: number of instances.
      batch_size: samples per batch.
      config: pipeline settings (shapes of the batch).
      seed: stream seed; position: stream position to start from.
      workers: background threads; prefetch: samples prepared ahead.
      groups: optional ``(size,)`` group of each instance.
    """

    def __init__(
        self,
        load: Callable,
        size: int,
        batch_size: int,
        config: PipelineConfig,
        seed: int = 0,
        position: int = 0,
        workers: int = 2,
        prefetch: int = 32,
        groups: np.ndarray | None = None,
    ):
        if size <= 0:
            raise ValueError("the dataset has no instances")
        if groups is not None and np.shape(groups) != (size,):
            raise ValueError(f"groups must have one entry per instance, shape ({size},), got {np.shape(groups)}")
        self._load, self._size, self.batch_size, self.config = load, size, batch_size, config
        self.seed, self.position = seed, position
        self.lost: collections.Counter = collections.Counter()
        self.lost_instances: dict[tuple, str] = {}
        self._workers, self._prefetch = workers, max(prefetch, batch_size)
        self._groups = None if groups is None else np.asarray(groups)
        if groups is not None and position % batch_size:
            raise ValueError(f"position {position} of a grouped stream must be a multiple of the batch size")
        self._plan_cache: dict[int, np.ndarray] = {}
        self._epoch_length = len(self._plan(0))  # grouped: each group rounded up to whole batches
        self._lock = threading.Lock()

    def _plan(self, epoch: int) -> np.ndarray:
        """The instance of each stream position of an epoch."""
        rng = np.random.default_rng([self.seed, epoch])
        if self._groups is None:
            return rng.permutation(self._size)
        batches = []
        for k in np.unique(self._groups):
            members = rng.permutation(np.flatnonzero(self._groups == k))
            filled = np.resize(members, -(-len(members) // self.batch_size) * self.batch_size)
            batches += list(filled.reshape(-1, self.batch_size))
        return np.concatenate([batches[j] for j in rng.permutation(len(batches))])

    def _instance(self, g: int) -> int:
        epoch = g // self._epoch_length
        with self._lock:
            if epoch not in self._plan_cache:
                self._plan_cache = {epoch: self._plan(epoch)}
            return int(self._plan_cache[epoch][g % self._epoch_length])

    def _sample(self, g: int):
        return self._load(self._instance(g), np.random.default_rng([self.seed, g]))

    def __iter__(self) -> Iterator[Batch]:
        with concurrent.futures.ThreadPoolExecutor(self._workers) as pool:
            pending = collections.deque()
            next_g = self.position
            lost_in_a_row = 0
            while True:
                while len(pending) < self._prefetch:
                    pending.append((next_g, pool.submit(self._sample, next_g)))
                    next_g += 1
                samples, taken = [], 0
                while len(samples) < self.batch_size if self._groups is None else taken < self.batch_size:
                    g, future = pending.popleft()
                    pending.append((next_g, pool.submit(self._sample, next_g)))
                    next_g += 1
                    taken += 1
                    result = future.result()
                    self.position = g + 1
                    if isinstance(result, Lost):
                        self.lost[result.kind] += 1
                        if result.key:
                            self.lost_instances[tuple(result.key)] = result.kind
                        lost_in_a_row += 1
                        if lost_in_a_row >= self._epoch_length:
                            raise RuntimeError(f"a whole epoch of instances is unusable: {dict(self.lost)}")
                        if self._groups is not None:
                            samples.append(result)
                    else:
                        samples.append(result)
                        lost_in_a_row = 0
                batch = stack_samples(samples, self.config)
                if self._groups is not None and batch.valid.any():
                    # Invalid rows take the batch's type, so that it stays one type.
                    batch = batch._replace(
                        symmetric=np.where(batch.valid, batch.symmetric, batch.symmetric[batch.valid][0])
                    )
                yield batch
