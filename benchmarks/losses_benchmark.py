"""Estimator loss, forward and forward + backward, for one sample.

500 pose hypotheses x 500 model points, jitted, on this machine. Variants: ADD
(non-symmetric objects), DenseFusion's nearest-point ADD-S, and the
symmetry-aware ADD with 2 symmetries (egg box) and 36 (a discretised can).
Ours alone: the reference's training step, its loss included, is timed beside ours
in the same run by ``benchmarks/vs_reference.py``.

    python benchmarks/losses_benchmark.py
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.lib3d import geometry
from ctxpose_jax.pose import losses

import common


def make_sample(n=500, m=500, seed=0):
    rng = np.random.default_rng(seed)
    model = jnp.asarray(rng.standard_normal((m, 3)) * 0.05, jnp.float32)
    R = geometry.quaternion_to_matrix(jnp.asarray(rng.standard_normal(4), jnp.float32))
    t = jnp.array([0.05, -0.02, 0.8], jnp.float32)
    target = geometry.transform_points(R, t, model)
    return dict(
        pred_r=jnp.asarray(rng.standard_normal((n, 4)), jnp.float32),
        pred_t=jnp.asarray(rng.standard_normal((n, 3)) * 0.01, jnp.float32),
        pred_c=jnp.asarray(rng.uniform(0.1, 0.9, n), jnp.float32),
        points=target[rng.integers(0, m, n)],
        model=model,
        target=target,
        R=R,
        t=t,
    )


def main():
    s = make_sample()
    variants = {"add": (False, None), "nearest_adds": (True, None)}
    for n_sym in (2, 36):
        angles = 2 * np.pi * np.arange(n_sym) / n_sym
        sym_R = geometry.axis_angle_to_matrix(
            jnp.tile(jnp.array([0.0, 0.0, 1.0]), (n_sym, 1)), jnp.asarray(angles, jnp.float32)
        )
        targets = losses.symmetric_targets(s["R"], s["t"], s["model"], sym_R, jnp.zeros((n_sym, 3)))
        variants[f"symmetry_aware_add_S{n_sym}"] = (True, targets)

    results = {}
    for name, (symmetric, targets) in variants.items():

        def objective(pred_r, pred_t, pred_c, targets=targets, symmetric=symmetric):
            return losses.estimator_loss(
                pred_r, pred_t, pred_c, s["points"], s["model"], s["target"], 0.015, symmetric, sym_targets=targets
            ).loss

        fwd = jax.jit(objective)
        fwd_bwd = jax.jit(jax.value_and_grad(objective, argnums=(0, 1, 2)))
        args = (s["pred_r"], s["pred_t"], s["pred_c"])
        entry = {"forward": common.time_call(fwd, *args), "forward_backward": common.time_call(fwd_bwd, *args)}
        results[name] = entry
    common.save("losses", {"hypotheses": 500, "model_points": 500, "results": results})


if __name__ == "__main__":
    main()
