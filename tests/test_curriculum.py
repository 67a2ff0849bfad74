"""The per-type curriculum: margins, decays, the refiner's start and schedule, JSON round trip."""

import json
import math

import numpy as np
import pytest

from ctxpose_jax.config import OptimConfig
from ctxpose_jax.training import curriculum

TYPES = ("symmetric", "nonsymmetric")
OPTIM = OptimConfig(steps=100, learning_rate=1e-3, lr_decay_rate=0.3, confidence_weight=0.015,
                    confidence_weight_decay_rate=0.3, decay_margin=0.016, refine_margin=0.013)  # fmt: skip


def test_starts_every_type_in_its_estimator_phase():
    c = curriculum.init_curriculum(TYPES, OPTIM)
    assert c.types == TYPES and c.best_overall == math.inf
    assert all(p == curriculum.TypeState(confidence_weight=0.015) for p in c.per_type)
    phases = curriculum.phases(c)
    np.testing.assert_allclose(phases.confidence_weight, [0.015, 0.015])
    assert phases.estimator.tolist() == [True, True] and phases.refiner.tolist() == [False, False]
    assert curriculum.learning_rates(c, OPTIM, 0) == {
        "trunk": 1e-3,
        "heads/symmetric": 1e-3,
        "heads/nonsymmetric": 1e-3,
        "refiners/symmetric": pytest.approx(3e-4),
        "refiners/nonsymmetric": pytest.approx(3e-4),
    }


def test_decay_margin_decays_w_and_the_heads_rate_of_that_type_only():
    c = curriculum.init_curriculum(TYPES, OPTIM)
    c, restart = curriculum.update(c, OPTIM, {"symmetric": 0.02, "nonsymmetric": 0.015}, step=10)
    assert restart == ["heads/nonsymmetric"]
    sym, nonsym = c.per_type
    assert (sym.decayed, sym.confidence_weight, sym.best) == (False, 0.015, 0.02)
    assert nonsym.decayed and nonsym.confidence_weight == pytest.approx(0.015 * 0.3) and not nonsym.refining
    np.testing.assert_allclose(curriculum.phases(c).confidence_weight, [0.015, 0.0045], rtol=1e-6)
    rates = curriculum.learning_rates(c, OPTIM, 10)
    assert rates["heads/nonsymmetric"] == pytest.approx(3e-4) and rates["heads/symmetric"] == 1e-3
    # The shared trunk decays only once every type has decayed.
    assert rates["trunk"] == 1e-3
    # A worse distance later neither undoes the decay nor restarts anything, and best keeps the minimum.
    c, restart = curriculum.update(c, OPTIM, {"nonsymmetric": 0.05}, step=20)
    assert restart == [] and c.per_type[1].decayed and c.per_type[1].best == 0.015
    c, restart = curriculum.update(c, OPTIM, {"symmetric": 0.0159}, step=30)
    assert restart == ["heads/symmetric"]
    assert curriculum.learning_rates(c, OPTIM, 30)["trunk"] == pytest.approx(3e-4)


def test_refine_margin_starts_the_refiner_and_freezes_the_head():
    c = curriculum.init_curriculum(TYPES, OPTIM)
    # Below both margins at once: the decay and the refiner start together, in that order.
    c, restart = curriculum.update(c, OPTIM, {"symmetric": 0.012}, step=40)
    assert restart == ["heads/symmetric", "refiners/symmetric"]
    assert c.per_type[0].refining and c.per_type[0].refine_step == 40
    phases = curriculum.phases(c)
    assert phases.estimator.tolist() == [False, True] and phases.refiner.tolist() == [True, False]
    # The refiner phase starts once: a later, better distance keeps its start step.
    c, restart = curriculum.update(c, OPTIM, {"symmetric": 0.005}, step=60)
    assert restart == [] and c.per_type[0].refine_step == 40 and c.per_type[0].best == 0.005
    # A type without a measurement (none of its objects in the validation set) is left alone.
    assert c.per_type[1] == curriculum.TypeState(confidence_weight=0.015)


def test_refine_start_fraction_forces_the_refiner_at_that_step():
    optim = OPTIM._replace(refine_start_fraction=0.5)
    c = curriculum.init_curriculum(TYPES, optim)
    c, restart = curriculum.update(c, optim, {"symmetric": 0.5, "nonsymmetric": 0.5}, step=49)
    assert restart == []
    c, restart = curriculum.update(c, optim, {"symmetric": 0.5, "nonsymmetric": 0.5}, step=50)
    assert restart == ["refiners/symmetric", "refiners/nonsymmetric"]
    assert all(p.refining and not p.decayed and p.refine_step == 50 for p in c.per_type)


def test_cosine_schedule_runs_the_refiner_from_its_own_start():
    optim = OPTIM._replace(lr_schedule="cosine")
    c = curriculum.init_curriculum(TYPES, optim)
    c, _ = curriculum.update(c, optim, {"symmetric": 0.01}, step=60)
    rates = curriculum.learning_rates(c, optim, 60)
    # The refiner's cosine starts at its decayed rate at step 60 and reaches 0 at the last step.
    assert rates["refiners/symmetric"] == pytest.approx(3e-4)
    assert curriculum.learning_rates(c, optim, 80)["refiners/symmetric"] == pytest.approx(1.5e-4)
    assert curriculum.learning_rates(c, optim, 100)["refiners/symmetric"] == pytest.approx(0.0, abs=1e-15)
    # The heads' and the trunk's cosine run over all the steps.
    assert rates["heads/nonsymmetric"] == pytest.approx(1e-3 * 0.5 * (1 + math.cos(math.pi * 0.6)))
    assert rates["heads/symmetric"] == pytest.approx(3e-4 * 0.5 * (1 + math.cos(math.pi * 0.6)))
    assert curriculum.learning_rates(c, optim, 0)["trunk"] == pytest.approx(1e-3)


def test_densefusion_mode_has_one_shared_type():
    c = curriculum.init_curriculum(("shared",), OPTIM)
    c, restart = curriculum.update(c, OPTIM, {"shared": 0.014}, step=5)
    assert restart == ["heads/shared"]
    rates = curriculum.learning_rates(c, OPTIM, 5)
    assert set(rates) == {"trunk", "heads/shared", "refiners/shared"}
    assert rates["trunk"] == rates["heads/shared"] == pytest.approx(3e-4)


def test_json_round_trip_keeps_an_infinite_best():
    c = curriculum.init_curriculum(TYPES, OPTIM)
    c, _ = curriculum.update(c, OPTIM, {"symmetric": 0.012}, step=40)
    text = json.dumps(curriculum.to_json(c))  # inf is written as Infinity, as checkpoints store it
    back = curriculum.from_json(json.loads(text))
    assert back == c and back.per_type[1].best == math.inf and back.best_overall == math.inf
    assert isinstance(back.per_type[0], curriculum.TypeState)
