"""Can the networks and losses fit a fixed batch? A diagnostic for slow learning.

    python scripts/overfit_check.py [--lr 1e-3] [--steps 200]

Takes 8 fixed non-symmetric training samples of the demo's synthetic data (generated
if missing), trains the demo's model on that one batch and prints the ADD of the most
confident hypothesis per sample every 25 steps. On the 2-core machine: the median
ADD falls from 43 cm to 8.6 mm in 200 steps (lr 1e-3, about 2 minutes), so
when the demo's held-out accuracy stays low it is the budget, not the learning.
"""

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.configs import load_config
from ctxpose_jax.data import input_pipeline
from ctxpose_jax.evaluation import pose_accuracy
from ctxpose_jax.models import ModelConfig, PoseBatch, pose_model
from ctxpose_jax.pose import training_step
from ctxpose_jax.training import datasets


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    config = load_config("demo")._replace(progress=False)
    train_ds, _, _ = datasets.open_splits(config.data)
    pipe = config.pipeline._replace(augment=False)
    rng, samples, i = np.random.default_rng(0), [], 0
    while len(samples) < 8:
        sample = train_ds.sample(i, pipe, rng)
        i += 7
        if isinstance(sample, input_pipeline.Sample) and not sample.symmetric:
            samples.append(sample)
    batch = input_pipeline.stack_samples(samples, pipe)
    # The reference networks (raw cloud, quaternion hypotheses, float32) on the demo's data.
    model_config = ModelConfig(len(train_ds.object_ids), config.model.encoder, config.model.mode)
    model = pose_model(model_config)
    params = model.init(
        jax.random.PRNGKey(0), PoseBatch(batch.image, batch.points, batch.choose, batch.obj, batch.symmetric)
    )
    state = training_step.set_learning_rates(
        training_step.init_state(params, model_config.mode, 1),
        {g: args.lr for g in training_step.param_groups(model_config.mode)},
    )
    phases = training_step.Phases(jnp.full((2,), config.optim.w), jnp.array([True, True]), jnp.array([False, False]))
    sym = tuple(jnp.asarray(a) for a in train_ds.symmetry_arrays(config.optim.sym_disc_step))
    step = jax.jit(functools.partial(training_step.train_step, model=model, config=model_config), donate_argnums=0)
    evaluate = jax.jit(functools.partial(pose_accuracy.eval_step, model=model, iterations=0))
    start = time.perf_counter()
    for k in range(args.steps):
        state, metrics = step(state, batch, phases, sym)
        if k % 25 == 0 or k == args.steps - 1:
            add = np.asarray(evaluate(state.params, batch)["add"][0])
            print(
                f"step {k + 1}: loss {float(metrics.loss):.4f}, ADD per sample (mm) {np.round(1000 * add).astype(int)}"
                f", median {1000 * np.median(add):.1f} mm, {time.perf_counter() - start:.0f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
