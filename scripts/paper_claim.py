"""The paper's claim on one benchmark: context-aware vs DenseFusion, same data and budget.

    python scripts/paper_claim.py [--config lmo8_synth] [--seeds 0] [--variants densefusion ...]
                                  [--timing] [--workdir workdir/paper_claim/CONFIG] [--out WORKDIR/table.md]

Trains every variant with the ``--config`` experiment (default ``lmo8_synth``, the
learning recipe of docs/learning.md; ``lmo8_synth_baseline`` is the paper's settings:
synthetic scenes of the 8 real LineMOD-Occlusion models, one fixed dataset, the same
steps, batch size and seed for all; light encoder), evaluates each on the same
held-out scenes after 0, 2 and 10 refinement iterations (and ICP, where the config's
``eval.test_icp_iterations`` asks for it), and writes the comparison table to
``--out``. Variants:

- ``densefusion``: one estimator head and one refiner for all objects (the baseline);
- ``context_aware``: the paper, separate (deeper non-symmetric) heads and refiners;
- ``context_aware_symadd``: the paper with the symmetry-aware ADD for symmetric objects.

Each variant trains in ``WORKDIR/<variant>_seed<k>``; rerunning resumes or, when a run
is complete, only rebuilds the table (``--report-only`` never trains). ``--timing``
adds the per-variant step and inference times measured one after the other in one
process (the runs' own wall times depend on what else shared the machine).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from ctxpose_jax import config as config_lib  # noqa: E402
from ctxpose_jax.configs import load_config  # noqa: E402

import common  # noqa: E402  (benchmarks/common.py: machine description, timing)

VARIANTS = {
    "densefusion": ["model.mode=densefusion"],
    "context_aware": ["model.mode=context-aware"],
    "context_aware_symadd": ["model.mode=context-aware", "optim.symmetric_loss=symmetry_aware"],
}


def variant_config(name: str, seed: int, overrides=(), experiment: str = "lmo8_synth"):
    config = load_config(experiment)._replace(seed=seed)
    for assignment in [*VARIANTS[name], *overrides]:
        config = config_lib.parse_override(config, assignment)
    return config


def _same_settings(current: dict, saved: dict) -> bool:
    """Whether a finished run's ``config.json`` has the current settings (fields added
    to the configuration after the run, absent from its file, do not invalidate it)."""
    return all(
        _same_settings(current.get(k, {}), v) if isinstance(v, dict) else current.get(k) == v for k, v in saved.items()
    )


def _machine() -> str:
    m = common.machine()
    return f"{m['cpu']}, {m['cores_available']} cores, {m['devices']}, jax {m['jax']}, Python {m['python']}"


def write_table(runs: dict) -> str:
    """``runs``: variant -> list of results dicts (one per seed)."""
    first = next(iter(runs.values()))[0]
    objects = list(first["objects"])
    iterations = [i for i in first["mean"] if i != "0"]

    def cell(values):
        values = 100 * np.asarray(values)
        return f"{values.mean():.1f}" if len(values) == 1 else f"{values.mean():.1f} ± {values.std(ddof=1):.1f}"

    label = lambda i: i.replace("+icp", " it. + ICP") if i.endswith("+icp") else f"{i} it."
    header = "| object | sym. | " + " | ".join(f"{v} {label(i)}" for v in runs for i in iterations) + " |"
    lines = [header, "|---|---|" + "---:|" * (len(runs) * len(iterations))]
    for o in objects:
        sym = first["objects"][o]["symmetric"]
        row = [cell([r["objects"][o]["accuracy"][i] for r in results]) for results in runs.values() for i in iterations]
        lines.append(f"| {o} | {'yes' if sym else ''} | " + " | ".join(row) + " |")
    if "mean_by_type" in first:
        for kind in ("symmetric", "nonsymmetric"):
            row = [cell([r["mean_by_type"][kind][i] for r in results]) for results in runs.values() for i in iterations]
            lines.append(f"| mean, {kind.replace('nons', 'non-s')} | | " + " | ".join(row) + " |")
    means = [cell([r["mean"][i] for r in results]) for results in runs.values() for i in iterations]
    lines.append("| **mean** | | " + " | ".join(f"**{m}**" for m in means) + " |")
    timing = [
        "| variant | seeds | training (min) | inference per object (ms, 10 it.) | mean, 0 it. |",
        "|---|---:|---:|---:|---:|",
    ]
    for v, results in runs.items():
        timing.append(
            f"| {v} | {len(results)} | {np.mean([r['train_seconds'] for r in results]) / 60:.1f} | "
            f"{1000 * np.mean([r['inference_seconds_per_instance'] for r in results]):.1f} | "
            f"{cell([r['mean']['0'] for r in results])} |"
        )
    return "\n".join([*lines, "", *timing, ""])


def time_variants(variants, experiment: str, repeats: int = 10) -> dict:
    """Median ms of one training step (estimator phase, then refiner phase) and of
    inference per object (2 and 10 refinement iterations), every variant on the
    same batch of 8 training samples, one after the other in this process: the
    training runs' wall times are not comparable when other work shared the cores."""
    import functools

    import jax
    import jax.numpy as jnp

    from ctxpose_jax.evaluation import pose_accuracy
    from ctxpose_jax.models import ModelConfig, PoseBatch, pose_model
    from ctxpose_jax.models.estimator import TYPES
    from ctxpose_jax.pose import training_step
    from ctxpose_jax.training import datasets

    def median_ms(fn):
        return common.time_call(fn, repeats=repeats, warmup=1)["median_ms"]

    out = {}
    for name in variants:
        config = variant_config(name, 0, experiment=experiment)
        train_ds, _, _ = datasets.open_splits(config.data)
        pipeline = config.pipeline._replace(augment=False)
        _, batch = next(pose_accuracy.evaluation_batches(train_ds, pipeline, config.optim.batch_size, 0))
        model_config = ModelConfig(len(train_ds.object_ids), config.model.encoder, config.model.mode)
        model = pose_model(model_config)
        pose_batch = PoseBatch(batch.image, batch.points, batch.choose, batch.obj, batch.symmetric)
        params = model.init(jax.random.PRNGKey(0), pose_batch)
        sym = tuple(jnp.asarray(a) for a in train_ds.symmetry_arrays(config.optim.sym_disc_step))
        types = len(TYPES[model_config.mode])
        entry = {}
        for phase, (est, ref) in {"estimator_step_ms": (True, False), "refiner_step_ms": (False, True)}.items():
            phases = training_step.Phases(jnp.full(types, config.optim.w), jnp.full(types, est), jnp.full(types, ref))
            step = jax.jit(
                functools.partial(
                    training_step.train_step,
                    model=model,
                    config=model_config,
                    symmetric_loss=config.optim.symmetric_loss,
                    train_estimator=est,
                    train_refiner=ref,
                )
            )
            state = training_step.init_state(params, model_config.mode, 0)
            entry[phase] = median_ms(lambda: step(state, batch, phases, sym)[1].loss)
        for iterations in (2, 10):
            fn = jax.jit(model.estimate_pose, static_argnums=2)
            entry[f"inference_{iterations}it_ms_per_object"] = (
                median_ms(lambda: fn(params, pose_batch, iterations).rotations) / config.optim.batch_size
            )
        out[name] = entry
        print(name, {k: round(v, 1) for k, v in entry.items()}, flush=True)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--config", default="lmo8_synth", help="base experiment (ctxpose_jax/configs/NAME)")
    parser.add_argument("--workdir", default=None, help="default: workdir/paper_claim/CONFIG")
    parser.add_argument("--out", default=None, help="where the Markdown table goes (default: WORKDIR/table.md)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PART.FIELD=VALUE",
        help="override a config field for every variant",
    )
    parser.add_argument("--report-only", action="store_true", help="only rebuild the table from finished runs")
    parser.add_argument(
        "--timing", action="store_true", help="also time a training step and inference of every variant in this process"
    )
    args = parser.parse_args(argv)
    args.workdir = args.workdir or f"workdir/paper_claim/{args.config}"
    args.out = args.out or f"{args.workdir}/table.md"
    from ctxpose_jax.training import train_pose

    runs = {}
    for name in args.variants:
        for seed in args.seeds:
            workdir = pathlib.Path(args.workdir) / f"{name}_seed{seed}"
            results_file = workdir / "results.json"
            config = variant_config(name, seed, args.set, args.config)
            if not args.report_only:
                current = json.loads(json.dumps(config_lib.to_dict(config)))
                done = results_file.is_file() and _same_settings(
                    current, json.loads((workdir / "config.json").read_text())
                )
                if not done:
                    print(f"== {name}, seed {seed} -> {workdir}", flush=True)
                    train_pose.train_and_evaluate(config, workdir)
            if results_file.is_file():
                runs.setdefault(name, []).append(json.loads(results_file.read_text()))
    if not runs:
        raise SystemExit(f"no finished runs under {args.workdir}")
    table = write_table(runs)
    timing = time_variants(list(runs), args.config) if args.timing else {}
    if timing:
        table += (
            "\n".join(
                [
                    "",
                    "| variant | training step, estimator (ms, B = 8) | refiner step (ms) | "
                    "inference per object, 2 it. (ms) | 10 it. (ms) |",
                    "|---|---:|---:|---:|---:|",
                ]
                + [
                    f"| {v} | {t['estimator_step_ms']:.0f} | {t['refiner_step_ms']:.0f} | "
                    f"{t['inference_2it_ms_per_object']:.1f} | {t['inference_10it_ms_per_object']:.1f} |"
                    for v, t in timing.items()
                ]
            )
            + "\n"
        )
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"Machine: {_machine()}; config {args.config}\n\n{table}")
    (out.with_suffix(".json")).write_text(json.dumps({"machine": _machine(), "runs": runs, "timing": timing}, indent=2))
    print(table)


if __name__ == "__main__":
    main()
