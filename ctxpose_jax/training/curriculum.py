"""The training curriculum of the reference DenseFusion, per object type, as a
value and pure functions of it.

Per type (symmetric / non-symmetric in context-aware mode, one type in
densefusion mode):

1. the estimator learns (trunk and the type's head);
2. when the type's validation distance falls below ``decay_margin``, its learning
   rate and ``confidence_weight`` are multiplied by ``lr_decay_rate`` /
   ``confidence_weight_decay_rate`` and its
   head's Adam restarts;
3. below ``refine_margin`` (or at ``refine_start_fraction`` of the steps, our
   addition for short budgets) its head is frozen and its refiner learns, with a
   fresh Adam at the decayed learning rate.

The shared trunk learns while any type is in its estimator phase; its learning
rate decays when every type has decayed. The host keeps a :class:`Curriculum`
between steps; :func:`phases` turns it into the traced switches of the jitted
step, so that a phase change never recompiles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from ctxpose_jax.config import OptimConfig
from ctxpose_jax.pose.training_step import Phases

__all__ = [
    "TypeState",
    "Curriculum",
    "init_curriculum",
    "update",
    "phases",
    "learning_rates",
    "to_json",
    "from_json",
]


class TypeState(NamedTuple):
    confidence_weight: float  #: the objective's w, the confidence regulariser's weight
    decayed: bool = False  #: the decay margin was reached
    refining: bool = False  #: the refiner phase is on (the estimator head is frozen)
    best: float = math.inf  #: lowest validation distance so far (metres)
    refine_step: int = 0  #: the step at which the refiner phase began


class Curriculum(NamedTuple):
    types: tuple[str, ...]  #: object types, in the order of the networks' type index
    per_type: tuple[TypeState, ...]  #: per type
    best_overall: float = math.inf  #: lowest mean validation distance (the best checkpoint's)


def init_curriculum(types, optim: OptimConfig) -> Curriculum:
    """Every type in its estimator phase."""
    return Curriculum(tuple(types), tuple(TypeState(confidence_weight=optim.confidence_weight) for _ in types))


def update(curriculum: Curriculum, optim: OptimConfig, distances: dict[str, float], step: int):
    """Applies the margins to the validation ``distances`` (per type) measured at
    ``step``. Returns ``(curriculum, groups)``: the new curriculum and the
    optimiser groups whose Adam restarts."""
    per_type, restart = list(curriculum.per_type), []
    forced = optim.refine_start_fraction < 1.0 and step >= optim.refine_start_fraction * optim.steps
    for k, t in enumerate(curriculum.types):
        if t not in distances:
            continue
        p = per_type[k]._replace(best=min(per_type[k].best, distances[t]))
        if p.best < optim.decay_margin and not p.decayed:
            p = p._replace(decayed=True, confidence_weight=optim.confidence_weight * optim.confidence_weight_decay_rate)
            restart.append(f"heads/{t}")
        if (p.best < optim.refine_margin or forced) and not p.refining:
            p = p._replace(refining=True, refine_step=step)
            restart.append(f"refiners/{t}")
        per_type[k] = p
    return curriculum._replace(per_type=tuple(per_type)), restart


def phases(curriculum: Curriculum) -> Phases:
    """The traced per-type switches and ``w`` of a training step."""
    p = curriculum.per_type
    return Phases(
        jnp.array([x.confidence_weight for x in p], jnp.float32),
        jnp.array([not x.refining for x in p]),
        jnp.array([x.refining for x in p]),
    )


def learning_rates(curriculum: Curriculum, optim: OptimConfig, step: int) -> dict[str, float]:
    """Learning rate of every optimiser group at ``step`` (decay factor and schedule)."""

    def rate(decayed: bool, start: int):
        lr = optim.learning_rate * (optim.lr_decay_rate if decayed else 1.0)
        if optim.lr_schedule == "cosine":
            span = max(optim.steps - start, 1)
            lr *= 0.5 * (1 + math.cos(math.pi * min(max(step - start, 0) / span, 1.0)))
        return lr

    rates = {"trunk": rate(all(p.decayed for p in curriculum.per_type), 0)}
    for t, p in zip(curriculum.types, curriculum.per_type, strict=True):
        rates[f"heads/{t}"] = rate(p.decayed, 0)
        rates[f"refiners/{t}"] = rate(True, p.refine_step)
    return rates


def to_json(curriculum: Curriculum) -> dict:
    return {
        "types": list(curriculum.types),
        "per_type": [p._asdict() for p in curriculum.per_type],
        "best_overall": curriculum.best_overall,
    }


def from_json(data: dict) -> Curriculum:
    """The inverse of :func:`to_json`; also reads the earlier layout of checkpoints (``"progress"``
    and ``"w"`` for ``"per_type"`` and ``"confidence_weight"``), so that they resume."""
    per_type = data["per_type"] if "per_type" in data else data["progress"]
    rename = lambda p: {("confidence_weight" if k == "w" else k): v for k, v in p.items()}
    return Curriculum(
        tuple(data["types"]), tuple(TypeState(**rename(p)) for p in per_type), float(data["best_overall"])
    )
