"""The segmenter's training step and forward pass for several architectures, in one run.

What a segmenter study (``ctxpose-study --stage segmenter``) pays per step: the
``lmo8_synth`` segmenter stage's step (group normalisation, Adam, the weighted
cross-entropy, batch 4 of LM-O's 640 x 480 frames at the network's scale: 192 x
256 at 0.4), jitted with the state donated as in ``train_segmenter``, and one frame's
forward pass (batch 1). The architectures are timed in alternating rounds so that
the ratios come from the same minutes of the machine; medians over rounds.

    python benchmarks/segmenter_benchmark.py [--rounds 3] [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import statistics

import jax
import jax.numpy as jnp
import optax

from ctxpose_jax.segmentation import semantic
from ctxpose_jax.training.train_segmenter import segmenter_train_step

import common

ARCHITECTURES = {  # name: (widths, stem, scale)
    "base (12-24-48-96, full resolution)": ((12, 24, 48, 96), 1, 0.4),
    "stem 2 (12-24-48-96, half resolution)": ((12, 24, 48, 96), 2, 0.4),
    "stem 2, wide (24-48-96-192, half resolution)": ((24, 48, 96, 192), 2, 0.4),
    "stem 2 at scale 0.8 (12-24-48-96, the base's stage sizes)": ((12, 24, 48, 96), 2, 0.8),
}


def contestant(widths, stem, scale, batch: int):
    config = semantic.SegmenterConfig(8, scale, widths, "group", stem)
    net = semantic.network(config)
    size = semantic.network_size(480, 640, scale, net.size_multiple)
    key = jax.random.PRNGKey(0)
    images = jax.random.normal(key, (batch, *size, 3))
    labels = jax.random.randint(key, (batch, *size), 0, 9)
    params = jax.jit(net.init)(key, images[:1])
    tx = optax.adam(1e-3)
    class_weights = jnp.array([1.0] + [5.0] * 8)
    step = jax.jit(
        functools.partial(segmenter_train_step, net=net, tx=tx, class_weights=class_weights), donate_argnums=0
    )
    state = {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": tx.init(params)}
    holder = [state]

    def train():
        holder[0], loss = step(holder[0], images, labels)
        return loss

    forward = jax.jit(net.apply)
    parameters = sum(x.size for x in jax.tree.leaves(params))
    return train, (lambda: forward(holder[0]["params"], images[:1])), parameters, size


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    built = {name: contestant(*architecture, args.batch) for name, architecture in ARCHITECTURES.items()}
    rounds = {name: {"train_step_ms": [], "forward_ms": []} for name in built}
    for _ in range(args.rounds):
        for name, (train, forward, _, _) in built.items():
            rounds[name]["train_step_ms"].append(common.time_call(train, repeats=args.repeats)["median_ms"])
            rounds[name]["forward_ms"].append(common.time_call(forward, repeats=args.repeats)["median_ms"])
    base = next(iter(built))
    results = {}
    for name, timed in rounds.items():
        step_ms, forward_ms = statistics.median(timed["train_step_ms"]), statistics.median(timed["forward_ms"])
        results[name] = {
            "parameters": built[name][2],
            "network_image": list(built[name][3]),
            "train_step_ms": step_ms,
            "forward_ms": forward_ms,
            "train_step_rounds_ms": timed["train_step_ms"],
            "forward_rounds_ms": timed["forward_ms"],
            "train_step_speedup_vs_base": statistics.median(rounds[base]["train_step_ms"]) / step_ms,
        }
    common.save(
        "segmenter",
        {"batch": args.batch, "frame": [480, 640], "norm": "group", "rounds": args.rounds, "results": results},
    )


if __name__ == "__main__":
    main()
