"""Training throughput of the demo's step: recipes side by side, loader vs memory.

For the demo config as it is and for the variants named below (each a set of
config overrides), one estimator training step on real batches of the demo's
dataset: median time, samples per second, XLA's FLOP count of the compiled step
and the rate it implies, next to this machine's float32 and bfloat16 matrix-product
rates measured in the same run (2048^3). XLA counts every branch of the type
dispatch (each head on the whole batch and the sample-by-sample path), so the FLOP
count and rate are upper bounds of the work done, not the work itself. Then the
demo's step fed by the threaded loader against the same step fed batches held in
memory.

    python benchmarks/demo_throughput.py [--repeats 12]

Needs the demo's dataset (``python train.py`` generates it into data/synth).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import jax.numpy as jnp

from ctxpose_jax import config as config_lib
from ctxpose_jax.configs import load_config
from ctxpose_jax.models import PoseBatch, pose_model, precision
from ctxpose_jax.pose import training_step
from ctxpose_jax.training import datasets, train_pose

import common

#: Recipes compared with the demo config (overrides of it).
VARIANTS = {
    "reference recipe (256 points, raw cloud, quaternions only, float32, mixed batches)": [
        "pipeline.num_points=256",
        "pipeline.num_model_points=256",
        "model.centre_points=False",
        "model.dense_coordinates=False",
        "model.compute_dtype=float32",
        "optim.batches_by_type=False",
    ],
    "demo, float32": ["model.compute_dtype=float32"],
    "demo, mixed batches": ["optim.batches_by_type=False"],
    "demo": [],
}


def matmul_rates(n: int = 2048) -> dict:
    a = jnp.ones((n, n), jnp.float32)
    f32 = jax.jit(lambda x, y: x @ y)
    bf16 = jax.jit(lambda x, y: precision.bfloat16_matmul(x, y))
    out = {}
    for name, fn in (("float32", f32), ("bfloat16_operands_float32_accumulation", bf16)):
        t = common.time_call(fn, a, a, repeats=10)
        out[name + "_gflops"] = 2 * n**3 / t["median_ms"] / 1e6
    return out


def _setup(config):
    train_ds, _, _ = datasets.open_splits(config.data)
    mc = train_pose.model_config_for(config, train_ds)
    model = pose_model(mc)
    loader = train_ds.loader(
        config.pipeline, config.optim.batch_size, seed=0, workers=config.loader_workers,
        by_type=config.optim.batches_by_type,
    )  # fmt: skip
    batches = iter(loader)
    held = [next(batches) for _ in range(8)]
    params = model.init(
        jax.random.PRNGKey(0), PoseBatch(held[0].image, held[0].points, held[0].choose, held[0].obj, held[0].symmetric)
    )
    fn = jax.jit(
        functools.partial(
            training_step.train_step, model=model, config=mc, coordinate_weight=config.optim.coordinate_weight
        ),
        donate_argnums=0,
    )
    phases = training_step.Phases(
        jnp.full(2, config.optim.confidence_weight), jnp.array([True, True]), jnp.array([False, False])
    )
    sym = tuple(jnp.asarray(a) for a in train_ds.symmetry_arrays(config.optim.sym_disc_step))
    return train_ds, mc, params, fn, phases, sym, held, batches


def step_throughput(config, repeats: int) -> dict:
    _, mc, params, fn, phases, sym, held, _ = _setup(config)
    state = training_step.init_state(params, mc.mode, 0)
    flops = fn.lower(state, held[0], phases, sym).compile().cost_analysis()
    flops = (flops[0] if isinstance(flops, list) else flops).get("flops", float("nan"))
    state, m = fn(state, held[0], phases, sym)
    jax.block_until_ready(m.loss)
    times = []
    for k in range(repeats):
        start = time.perf_counter()
        state, m = fn(state, held[k % len(held)], phases, sym)
        jax.block_until_ready(m.loss)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    return {
        "median_ms": 1e3 * seconds,
        "samples_per_second": config.optim.batch_size / seconds,
        "gflop_per_step": flops / 1e9,
        "gflops": flops / seconds / 1e9,
        "compute_dtype": mc.compute_dtype,
    }


def loader_vs_memory(config, steps_: int = 40) -> dict:
    train_ds, mc, params, fn, phases, sym, held, batches = _setup(config)

    def loop(next_batch):
        state = training_step.init_state(jax.tree.map(jnp.copy, params), mc.mode, 0)  # the step donates its state
        state, m = fn(state, held[0], phases, sym)
        jax.block_until_ready(m.loss)
        start = time.perf_counter()
        for _ in range(steps_):
            state, m = fn(state, next_batch(), phases, sym)
            float(m.loss)  # the training loop reads the loss every step
        return time.perf_counter() - start

    for _ in range(len(train_ds) // config.optim.batch_size + 1):  # one epoch: frames decoded once, as after it
        next(batches)
    cycle = iter(range(10**9))
    real = [loop(lambda: next(batches)) for _ in range(2)]
    memory = [loop(lambda: held[next(cycle) % len(held)]) for _ in range(2)]
    return {
        "steps": 2 * steps_,
        "seconds_with_loader": sum(real),
        "seconds_in_memory": sum(memory),
        "slowdown": sum(real) / sum(memory) - 1.0,
        "note": f"frames decoded once (first epoch) before timing; {config.loader_workers} loader threads",
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=12)
    args = parser.parse_args()
    base = load_config("demo")
    results = {"matmul": matmul_rates(), "bfloat16_is_fast": precision.bfloat16_is_fast(), "steps": {}}
    print(results["matmul"], flush=True)
    for name, overrides in VARIANTS.items():
        config = base
        for o in overrides:
            config = config_lib.parse_override(config, o)
        r = step_throughput(config, args.repeats)
        results["steps"][name] = dict(r, overrides=overrides)
        print(
            f"{name}: {r['median_ms']:.0f} ms/step, {r['samples_per_second']:.1f} samples/s, "
            f"{r['gflop_per_step']:.1f} GFLOP, {r['gflops']:.0f} GFLOP/s",
            flush=True,
        )
    results["loader"] = loader_vs_memory(base)
    print(f"loader slowdown: {100 * results['loader']['slowdown']:.1f} %", flush=True)
    common.save("demo_throughput", results)


if __name__ == "__main__":
    main()
