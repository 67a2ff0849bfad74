"""The pretrained segmenter's training step, the release's recipe (EfficientNet-Lite0 frozen, the
decoder of width 96 learning, 4 crops of 256 x 320, Adam), of this tree and optionally of other
checkouts of ctxpose-jax, each timed in its own process, the processes alternating, medians over
rounds.

    python benchmarks/segmenter_step.py [--against PATH ...] [--rounds 3] [--repeats 10]

``--against PATH``: the root of another checkout (e.g. ``git worktree add PATH COMMIT``), run with
``PATH`` first on ``PYTHONPATH`` and this tree's installed dependencies; its step is
``segmentation.training_step.train_step`` or, in versions before that module, the same step as
``training.train_segmenter.segmenter_train_step`` on a dict state.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def worker(repeats: int) -> dict:
    """Times the step in this process, with whichever ``ctxpose_jax`` the path finds first."""
    import functools
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    import ctxpose_jax
    from ctxpose_jax.segmentation import semantic

    config = semantic.SegmenterConfig(num_objects=8, scale=1.0, norm="group", backbone="efficientnet-lite0")
    params = semantic.init_params(config, jax.random.PRNGKey(0), (256, 320))
    tx = optax.adam(1e-3)
    net = semantic.network(config)
    weights = jnp.ones(config.num_objects + 1, jnp.float32)
    try:
        from ctxpose_jax.segmentation import training_step

        trainable, frozen = training_step.split_trainable(params, 0)
        state = training_step.init_state(trainable, tx)
        step = jax.jit(functools.partial(training_step.train_step, net=net, class_weights=weights))
    except ImportError:  # a version before segmentation/training_step.py
        from ctxpose_jax.training import train_segmenter

        trainable, frozen = train_segmenter.split_trainable(params, 0)
        state = {"step": jnp.zeros((), jnp.int32), "params": trainable, "opt_state": tx.init(trainable)}
        step = jax.jit(functools.partial(train_segmenter.segmenter_train_step, net=net, tx=tx, class_weights=weights))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.standard_normal((4, 256, 320, 3)), jnp.float32)
    labels = jnp.asarray(rng.integers(0, config.num_objects + 1, (4, 256, 320)), jnp.int32)
    _, loss = jax.block_until_ready(step(state, images, labels, frozen))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(step(state, images, labels, frozen))
        times.append(1e3 * (time.perf_counter() - start))
    return {"package": str(pathlib.Path(ctxpose_jax.__file__).parents[1]), "median_ms": statistics.median(times),
            "loss": float(loss)}  # fmt: skip


def run_in(tree: pathlib.Path, repeats: int) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, __file__, "--worker", "--repeats", str(repeats)], env=env, cwd=tree,
                         capture_output=True, text=True, check=False)  # fmt: skip
    if out.returncode:
        raise SystemExit(f"{tree}: the step failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", type=pathlib.Path, action="append", default=[])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.repeats)))
        return
    trees = [ROOT, *(p.resolve() for p in args.against)]
    for tree in trees[1:]:
        if not (tree / "ctxpose_jax" / "__init__.py").is_file():
            raise SystemExit(f"--against {tree}: no ctxpose_jax package there")
    rounds = {str(t): [] for t in trees}
    losses = {}
    for _ in range(args.rounds):
        for tree in trees:
            result = run_in(tree, args.repeats)
            if pathlib.Path(result["package"]).resolve() != tree:
                raise SystemExit(f"{tree}: the worker imported ctxpose_jax from {result['package']}")
            rounds[str(tree)].append(result["median_ms"])
            losses[str(tree)] = result["loss"]
    medians = {t: statistics.median(r) for t, r in rounds.items()}
    ours = medians[str(ROOT)]
    for tree, value in medians.items():
        print(f"{tree}: {value:.1f} ms a step ({value / ours:.2f}x this tree's)", flush=True)

    import common

    common.save("segmenter_step", {"rounds": args.rounds, "repeats": args.repeats, "medians_ms": medians,
                                   "rounds_ms": rounds, "first_loss": losses,
                                   "ratio_over_this_tree": {t: v / ours for t, v in medians.items()}})  # fmt: skip


if __name__ == "__main__":
    main()
