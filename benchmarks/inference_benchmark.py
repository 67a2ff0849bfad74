"""Jitted pose inference: estimator + 2 refinement iterations, 120x120 crops,
500 points, K objects of one frame in one call (K = 1, 4, 8), for the PSPNet
and the light encoder (context-aware mode, symmetric and non-symmetric objects
mixed). Also reports the achieved GFLOP/s (XLA's count of the compiled
program over its median time) against this machine's measured float32
matrix-multiply rate (2048 x 2048 float32).

    python benchmarks/inference_benchmark.py

Ours alone; the comparison with the reference DenseFusion is timed in the same run
by ``benchmarks/vs_reference.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.models import ModelConfig, PoseBatch, estimator, pose_model, refiner

import common


def flops_of(fn, *args) -> float:
    """XLA's FLOP count of ``fn(*args)`` (a loop-free program)."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost)["flops"])


def model_flops(config: ModelConfig, params, batch: PoseBatch, iterations: int) -> float:
    """FLOPs of ``estimate_pose``, counted part by part: XLA's cost analysis counts
    a loop body once, and the model loops over samples and iterations."""
    trunk = estimator.EstimatorTrunk(config.encoder)
    total = flops_of(trunk.apply, params["trunk"], batch.image, batch.points, batch.choose)
    features, colour = trunk.apply(params["trunk"], batch.image, batch.points, batch.choose)
    c_heads = estimator.estimator_heads(config.num_objects, config.mode, "c")
    rt_heads = estimator.estimator_heads(config.num_objects, config.mode, "rt")
    refiner_modules = refiner.refiners(config.num_objects, config.mode)
    for i in range(batch.obj.shape[0]):
        name = "shared" if config.mode == "densefusion" else ("symmetric" if batch.symmetric[i] else "nonsymmetric")
        one = lambda x: x[i : i + 1]
        total += flops_of(c_heads[name].apply, params["heads"][name], one(features), one(batch.obj))
        total += flops_of(rt_heads[name].apply, params["heads"][name], one(features)[:, :1], one(batch.obj))
        total += iterations * flops_of(
            refiner_modules[name].apply, params["refiners"][name], one(batch.points), one(colour), one(batch.obj)
        )
    return total


def matmul_peak(n: int = 2048) -> dict:
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    timing = common.time_call(f, a, a, repeats=10)
    return {"n": n, **timing, "gflops": 2 * n**3 / (timing["median_ms"] * 1e6)}


def batch_of(k: int, seed: int = 0) -> PoseBatch:
    rng = np.random.default_rng(seed)
    return PoseBatch(
        image=jnp.asarray(rng.standard_normal((k, 120, 120, 3)), jnp.float32),
        points=jnp.asarray(rng.standard_normal((k, 500, 3)) * 0.03 + [0, 0, 0.8], jnp.float32),
        choose=jnp.asarray(rng.integers(0, 120 * 120, (k, 500)), jnp.int32),
        obj=jnp.asarray(np.arange(k) % 8, jnp.int32),
        symmetric=jnp.asarray(np.arange(k) % 4 == 3),
    )


def main():
    peak = matmul_peak()
    results = {}
    for encoder in ("pspnet", "light"):
        config = ModelConfig(num_objects=8, encoder=encoder, mode="context-aware")
        model = pose_model(config)
        params = model.init(jax.random.key(0), batch_of(1))
        for k in (1, 4, 8):
            batch = batch_of(k)
            fn = jax.jit(model.estimate_pose, static_argnums=2)
            compiled = fn.lower(params, batch, 2).compile()
            timing = common.time_call(lambda p, b: compiled(p, b), params, batch, repeats=10)
            flops = model_flops(config, params, batch, 2)
            entry = {
                **timing,
                "per_object_ms": timing["median_ms"] / k,
                "gflop": flops / 1e9,
                "achieved_gflops": flops / (timing["median_ms"] * 1e6),
                "fraction_of_matmul_rate": flops / (timing["median_ms"] * 1e6) / peak["gflops"],
            }
            results[f"{encoder}_K{k}"] = entry
            print(
                f"{encoder} K={k}: {timing['median_ms']:.1f} ms ({entry['per_object_ms']:.1f} ms/object, "
                f"{entry['achieved_gflops']:.0f} GFLOP/s)",
                flush=True,
            )
    common.save(
        "inference",
        {
            "workload": "estimate_pose, 2 refinement iterations, 120x120 crop, 500 points, context-aware",
            "matmul_peak": peak,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
