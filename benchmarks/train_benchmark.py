"""Training throughput (samples per second) and the data loader's overhead.

1. One estimator training step (forward, loss, backward, Adam) for the PSPNet
   and the light encoder, B = 1 and 8, symmetric and non-symmetric samples,
   120x120 crops and 500 points as the reference (whose step is timed beside ours,
   in the same run, by ``benchmarks/vs_reference.py``).
2. The demo's training loop (light encoder, its crop and point counts, B = 8) fed
   by the real threaded loader from a synthetic BOP dataset, against the same loop
   fed one batch held in memory: the loader must cost at most 10 %.

    python benchmarks/train_benchmark.py [--dataset data/synth]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.data import input_pipeline as ip
from ctxpose_jax.models import ModelConfig, PoseBatch, pose_model
from ctxpose_jax.pose import training_step

import common


def synthetic_batch(b, crop, n, symmetric, seed=0):
    rng = np.random.default_rng(seed)
    cfg = ip.PipelineConfig(num_points=n, num_model_points=n, crop_size=crop)
    samples = []
    for i in range(b):
        model = rng.standard_normal((n, 3)).astype(np.float32) * 0.05
        t = np.array([0.0, 0.0, 0.8], np.float32)
        samples.append(
            ip.Sample(
                rng.standard_normal((crop, crop, 3)).astype(np.float32),
                (model + t).astype(np.float32),
                rng.integers(0, crop * crop, n).astype(np.int32),
                model,
                model + t,
                np.eye(3, dtype=np.float32),
                t,
                i % 8,
                symmetric,
            )
        )
    return ip.stack_samples(samples, cfg)


def make_step(encoder, num_objects=8):
    mc = ModelConfig(num_objects, encoder, "context-aware")
    model = pose_model(mc)
    fn = jax.jit(functools.partial(training_step.train_step, model=model, config=mc), donate_argnums=0)
    return mc, model, fn


def step_timing(encoder, b, symmetric, repeats=8):
    mc, model, fn = make_step(encoder)
    batch = synthetic_batch(b, 120, 500, symmetric)
    params = model.init(
        jax.random.PRNGKey(0), PoseBatch(batch.image, batch.points, batch.choose, batch.obj, batch.symmetric)
    )
    state = training_step.init_state(params, mc.mode, 0)
    phases = training_step.Phases(jnp.full(2, 0.015), jnp.array([True, True]), jnp.array([False, False]))
    sym = (jnp.tile(jnp.eye(3), (8, 1, 1, 1)), jnp.zeros((8, 1, 3)))
    state, m = fn(state, batch, phases, sym)
    jax.block_until_ready(m.loss)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state, m = fn(state, batch, phases, sym)
        jax.block_until_ready(m.loss)
        times.append(1e3 * (time.perf_counter() - start))
    ms = statistics.median(times)
    return {"median_ms": ms, "samples_per_second": 1e3 * b / ms}


def loader_overhead(dataset_dir, steps_=30):
    from ctxpose_jax.data import bop

    ds = bop.BopDataset(dataset_dir, "train", min_visib_fract=0.1)
    pipe = ip.PipelineConfig(num_points=256, num_model_points=256, crop_size=64, augment=True)
    mc = ModelConfig(len(ds.object_ids), "light", "context-aware")
    model = pose_model(mc)
    fn = jax.jit(functools.partial(training_step.train_step, model=model, config=mc), donate_argnums=0)
    loader = ds.loader(pipe, 8, seed=0, workers=2)
    batches = iter(loader)
    first = next(batches)
    params = model.init(
        jax.random.PRNGKey(0), PoseBatch(first.image, first.points, first.choose, first.obj, first.symmetric)
    )
    phases = training_step.Phases(jnp.full(2, 0.015), jnp.array([True, True]), jnp.array([False, False]))
    sym = tuple(jnp.asarray(a) for a in ds.symmetry_arrays(0.05))

    def loop(next_batch):
        state = training_step.init_state(jax.tree.map(jnp.copy, params), mc.mode, 0)  # the step donates its state
        state, m = fn(state, first, phases, sym)  # compiled and warm
        jax.block_until_ready(m.loss)
        start = time.perf_counter()
        for _ in range(steps_):
            state, m = fn(state, next_batch(), phases, sym)
        jax.block_until_ready(m.loss)
        return time.perf_counter() - start

    for _ in range(len(ds) // 8 + 1):  # one epoch: every frame decoded once, as after the first epoch
        next(batches)
    real = loop(lambda: next(batches))
    memory = loop(lambda: first)
    real_again = loop(lambda: next(batches))
    memory_again = loop(lambda: first)
    ratio = (real + real_again) / (memory + memory_again)
    return {
        "steps": steps_ * 2,
        "seconds_with_loader": real + real_again,
        "seconds_in_memory": memory + memory_again,
        "slowdown": ratio - 1.0,
        "note": "frames decoded once (first epoch) before timing; 2 loader threads",
    }


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", default="data/synth")
    args = parser.parse_args()
    results = {}
    for encoder in ("light", "pspnet"):
        for b in (1, 8):
            for kind in ("nonsymmetric", "symmetric"):
                r = step_timing(encoder, b, kind == "symmetric")
                results[f"{encoder}_B{b}_{kind}"] = r
                print(
                    f"{encoder} B={b} {kind}: {r['median_ms']:.0f} ms/step, {r['samples_per_second']:.1f} samples/s",
                    flush=True,
                )
    overhead = loader_overhead(args.dataset)
    print(f"loader slowdown: {100 * overhead['slowdown']:.1f} %", flush=True)
    common.save("train", {"steps": results, "loader": overhead})


if __name__ == "__main__":
    main()
