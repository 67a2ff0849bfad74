"""Training and evaluation: ``train_and_evaluate(config, workdir)``.

The curriculum follows the reference DenseFusion's ``train.py``, per object type
(symmetric / non-symmetric in context-aware mode, one type in densefusion mode):

1. the estimator learns (trunk and the type's head);
2. when the type's validation distance (ADD, or the nearest-point ADD-S for
   symmetric objects, of the most confident hypothesis; after refinement once
   the refiner runs) falls below ``decay_margin``, its learning rate and ``w``
   are multiplied by 0.3 and its Adam restarts;
3. below ``refine_margin`` (or at ``refine_start_fraction`` of the steps, our
   addition for short budgets) its estimator head is frozen and its refiner
   learns on ``refine_iterations`` iterated refinement inputs, with a fresh Adam
   at the decayed learning rate.

The shared trunk learns while any type is in its estimator phase; its learning
rate decays when every type has decayed. Dropout runs in steps that train the
estimator.

Everything needed to resume exactly is checkpointed (orbax, atomic): the
parameters, every optimiser state, the rng, the curriculum and the data loader's
position. ``WORKDIR`` gets ``checkpoints/latest``, ``checkpoints/best`` (lowest
validation distance), ``model/`` (the best parameters, for inference),
``metrics.jsonl``, ``curves.png``, ``report.md`` and ``results.json``.
"""

from __future__ import annotations

import functools
import json
import math
import pathlib
import shutil
import time
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from ctxpose_jax import checkpoints, input_pipeline, steps, visualization
from ctxpose_jax.config import TrainConfig
from ctxpose_jax.datasets import bop, linemod
from ctxpose_jax.models import ModelConfig, PoseBatch, layers, pose_model
from ctxpose_jax.models.estimator import TYPES

__all__ = ["train_and_evaluate", "load_datasets", "evaluate_split"]


def _synthetic_splits(config: TrainConfig):
    from ctxpose_jax.synth import writer

    plan = [
        (config.train_split, config.synth_train_scenes, 0),
        (config.val_split, config.synth_val_scenes, 1),
        (config.test_split, config.synth_test_scenes, 2),
    ]
    for split, scenes, offset in plan:
        # Held-out splits are new scenes from the same generator settings: other
        # seeds and scene ids, never an easier variant.
        gen = writer.GenerationConfig(
            objects=config.objects,
            scenes=scenes,
            frames_per_scene=config.synth_frames_per_scene,
            seed=config.synth_seed,
            split=split,
            first_scene=offset * 100000,
        )
        writer.generate(config.data_dir, gen, progress=config.progress)


def load_datasets(config: TrainConfig):
    """``(train, val, test)`` datasets of the config (generating synthetic data if missing)."""
    if config.data == "synthetic":
        _synthetic_splits(config)
    if config.data in ("synthetic", "bop"):
        make = lambda split: bop.BopDataset(
            config.data_dir, split, symmetric_ids=config.symmetric_ids, min_visib_fract=config.min_visib_fract
        )
    elif config.data == "linemod":
        sym = linemod.LINEMOD_SYMMETRIC if config.symmetric_ids is None else config.symmetric_ids
        make = lambda split: linemod.LinemodDataset(
            config.data_dir,
            split,
            symmetric_ids=sym,
            test_stride=config.linemod_test_stride if split == config.val_split else 1,
        )
    else:
        raise ValueError(f"data must be 'synthetic', 'bop' or 'linemod', got {config.data!r}")
    return make(config.train_split), make(config.val_split), make(config.test_split)


def _pipeline(config: TrainConfig, augment: bool) -> input_pipeline.PipelineConfig:
    return input_pipeline.PipelineConfig(
        num_points=config.num_points,
        num_model_points=config.num_model_points,
        crop_size=config.crop_size,
        reference_normalisation=config.reference_normalisation,
        augment=augment and config.augment,
        translation_noise=config.translation_noise,
        occlusion_probability=config.occlusion_probability,
    )


def _batches_of(dataset, config: TrainConfig, batch_size: int, seed: int, model_points: int = 0):
    """Every instance once, in order, in batches (lost ones marked invalid), with
    ``model_points`` model points per sample (0: ``config.num_model_points``)."""
    pipe = _pipeline(config, augment=False)
    pipe = pipe._replace(num_model_points=model_points or pipe.num_model_points)
    for start in range(0, len(dataset), batch_size):
        idx = list(range(start, min(start + batch_size, len(dataset))))
        samples = [dataset.sample(i, pipe, np.random.default_rng([seed, i])) for i in idx]
        samples += [input_pipeline.Lost(0, "padding")] * (batch_size - len(idx))
        yield idx, input_pipeline.stack_samples(samples, pipe)


@functools.lru_cache(maxsize=8)
def _jitted_eval(model, iterations: int, icp_iterations: int, icp_from: int):
    """One compiled evaluation step per model and stage list (validations reuse it)."""
    return jax.jit(
        functools.partial(
            steps.eval_step, model=model, iterations=iterations, icp_iterations=icp_iterations, icp_from=icp_from
        )
    )


def evaluate_split(
    model,
    params,
    dataset,
    config: TrainConfig,
    iterations: int,
    batch_size: int = 8,
    icp_iterations: int = 0,
    model_points: int = 0,
) -> dict:
    """Errors of every instance after 0..``iterations`` refinement steps and, with
    ``icp_iterations``, after ICP from ``config.refine_iterations`` refinements.

    Returns per instance arrays: ``obj_id``, ``lost``, ``add``/``adds``/``train_distance``/
    ``rotation_error`` (degrees)/``translation_error`` (metres) of shape ``(stages, n)``
    (stages of :func:`ctxpose_jax.steps.eval_step`), and ``seconds_per_instance`` of the jitted call
    (batches after the first, which compiles; NaN with a single batch). ``model_points``:
    model points per sample for ICP and the errors (0: ``config.num_model_points``).
    """
    fn = _jitted_eval(model, iterations, icp_iterations, min(config.refine_iterations, iterations))
    out = {"add": [], "adds": [], "train_distance": [], "rotation_error": [], "translation_error": []}
    obj_ids, lost, seconds, timed = [], [], 0.0, 0
    for b, (idx, batch) in enumerate(
        _batches_of(dataset, config, batch_size, seed=config.seed + 7, model_points=model_points)
    ):
        start = time.perf_counter()
        result = jax.device_get(fn(params, batch))
        if b > 0:  # the first call compiles
            seconds += time.perf_counter() - start
            timed += batch_size
        n = len(idx)
        for k in out:
            out[k].append(np.asarray(result[k])[:, :n])
        obj_ids += [dataset.object_ids[o] for o in batch.obj[:n]]
        lost += list(~batch.valid[:n])
    res = {k: np.concatenate(v, axis=1) for k, v in out.items()}
    res.update(
        obj_id=np.array(obj_ids),
        lost=np.array(lost, bool),
        seconds_per_instance=seconds / timed if timed else float("nan"),
    )
    return res


class _Curriculum:
    """Host-side phase bookkeeping per object type (checkpointed as JSON)."""

    def __init__(self, config: TrainConfig, types):
        self.types = list(types)
        self.state = {t: {"decayed": False, "refining": False, "w": config.w, "best": math.inf} for t in types}
        self.best_overall = math.inf

    def phases(self) -> steps.Phases:
        s = [self.state[t] for t in self.types]
        return steps.Phases(
            jnp.array([x["w"] for x in s], jnp.float32),
            jnp.array([not x["refining"] for x in s]),
            jnp.array([x["refining"] for x in s]),
        )

    def learning_rates(self, config: TrainConfig, step: int) -> dict[str, float]:
        def rate(decayed: bool, start: int):
            lr = config.learning_rate * (config.lr_decay_rate if decayed else 1.0)
            if config.lr_schedule == "cosine":
                span = max(config.steps - start, 1)
                lr *= 0.5 * (1 + math.cos(math.pi * min(max(step - start, 0) / span, 1.0)))
            return lr

        rates = {"trunk": rate(all(s["decayed"] for s in self.state.values()), 0)}
        for t, s in self.state.items():
            rates[f"heads/{t}"] = rate(s["decayed"], 0)
            rates[f"refiners/{t}"] = rate(True, s.get("refine_step", 0))
        return rates

    def update(self, config: TrainConfig, distances: dict[str, float], step: int) -> list[str]:
        """Applies the margins; returns the optimiser groups to restart."""
        reset = []
        for t, d in distances.items():
            s = self.state[t]
            s["best"] = min(s["best"], d)
            if s["best"] < config.decay_margin and not s["decayed"]:
                s["decayed"], s["w"] = True, config.w * config.w_decay_rate
                reset.append(f"heads/{t}")
            forced = step >= config.refine_start_fraction * config.steps and config.refine_start_fraction < 1.0
            if (s["best"] < config.refine_margin or forced) and not s["refining"]:
                s["refining"], s["refine_step"] = True, step
                reset.append(f"refiners/{t}")
        return reset

    def to_json(self):
        return {"state": self.state, "best_overall": self.best_overall}

    def load(self, data):
        self.state, self.best_overall = data["state"], data["best_overall"]


def _validation_distances(model, params, dataset, config, curriculum) -> dict[str, float]:
    iterations = config.refine_iterations
    res = evaluate_split(model, params, dataset, config, iterations, config.batch_size)
    out = {}
    for t in curriculum.types:
        if config.mode == "densefusion":
            sel = ~res["lost"]
        else:
            sym = np.array([o in dataset.symmetric_ids for o in res["obj_id"]])
            sel = ~res["lost"] & (sym if t == "symmetric" else ~sym)
        if not sel.any():
            continue
        row = iterations if curriculum.state[t]["refining"] else 0
        out[t] = float(np.mean(res["train_distance"][row][sel]))
    return out


def _state_tree(state: steps.TrainState) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "rng": state.rng}


def _manager(path: pathlib.Path) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(path.resolve(), options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True))


def _plot_curves(history: list[dict], path: pathlib.Path) -> None:
    """Training loss and validation distance against the step, drawn with OpenCV."""
    w, h, pad = 800, 300, 40
    image = np.full((h * 2, w, 3), 255, np.uint8)
    for panel, (key, label) in enumerate([("loss", "training loss"), ("val_distance", "validation distance (m)")]):
        pts = [(r["step"], r[key]) for r in history if key in r and np.isfinite(r[key])]
        y0 = panel * h
        cv2.putText(image, label, (pad, y0 + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        cv2.rectangle(image, (pad, y0 + pad), (w - pad, y0 + h - pad // 2), (200, 200, 200), 1)
        if len(pts) < 2:
            continue
        xs, ys = np.array(pts, float).T
        lo, hi = ys.min(), ys.max() if ys.max() > ys.min() else ys.min() + 1
        u = pad + (xs - xs.min()) / max(np.ptp(xs), 1) * (w - 2 * pad)
        v = y0 + h - pad // 2 - (ys - lo) / (hi - lo) * (h - 1.5 * pad)
        cv2.polylines(image, [np.stack([u, v], -1).astype(np.int32)], False, (200, 80, 0), 2)
        cv2.putText(image, f"{hi:.4g}", (2, y0 + pad + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
        cv2.putText(image, f"{lo:.4g}", (2, y0 + h - pad // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.imwrite(str(path), image)


def _test_stages(config: TrainConfig) -> list[tuple[str, int, str]]:
    """``(key, row of evaluate_split's arrays, column title)`` of each reported pose stage."""
    stages = [(str(i), i, f"{i} it.") for i in config.test_iterations]
    if config.test_icp_iterations:
        stages.append(
            (
                f"{config.refine_iterations}+icp",
                max(config.test_iterations) + 1,
                f"{config.refine_iterations} it. + ICP",
            )
        )
    return stages


def _report(test: dict, dataset, config: TrainConfig, seconds: dict) -> tuple[str, dict]:
    stages = _test_stages(config)
    rows, results = [], {"objects": {}, "iterations": list(config.test_iterations), "stages": [k for k, _, _ in stages]}
    header = (
        "| object | symmetric | instances | lost | "
        + " | ".join(f"ADD(-S) < 0.1 d, {title}" for _, _, title in stages)
        + " |"
    )
    rows += [header, "|---|---|---:|---:|" + "---:|" * len(stages)]
    means = {k: [] for k, _, _ in stages}
    for o in dataset.object_ids:
        sel = test["obj_id"] == o
        if not sel.any():
            continue
        sym = o in dataset.symmetric_ids
        err = test["adds" if sym else "add"][:, sel]
        ok = (err < 0.1 * dataset.diameters[o]) & ~test["lost"][sel]
        acc = {k: float(ok[row].mean()) for k, row, _ in stages}
        for k in acc:
            means[k].append(acc[k])
        results["objects"][int(o)] = {
            "symmetric": sym,
            "instances": int(sel.sum()),
            "lost": int(test["lost"][sel].sum()),
            "accuracy": acc,
        }
        rows.append(
            f"| {o} | {'yes' if sym else 'no'} | {int(sel.sum())} | {int(test['lost'][sel].sum())} | "
            + " | ".join(f"{100 * acc[k]:.1f}" for k in acc)
            + " |"
        )
    mean = {k: float(np.mean(v)) if v else 0.0 for k, v in means.items()}
    by_type = {}
    for name, want in (("symmetric", True), ("nonsymmetric", False)):
        accs = [r["accuracy"] for r in results["objects"].values() if r["symmetric"] == want]
        by_type[name] = {k: float(np.mean([a[k] for a in accs])) if accs else float("nan") for k in means}
        rows.append(
            f"| mean, {name.replace('nons', 'non-s')} | | | | "
            + " | ".join(f"{100 * by_type[name][k]:.1f}" for k in means)
            + " |"
        )
    rows.append("| mean | | | | " + " | ".join(f"{100 * mean[k]:.1f}" for k in means) + " |")
    if config.test_icp_iterations:
        final, final_row, final_title = stages[-1]
    else:
        i = max(config.test_iterations, key=lambda i: (i == config.refine_iterations, i))
        final, final_row, final_title = str(i), i, f"{i} it."
    found = ~test["lost"]
    nonsym = found & ~np.isin(test["obj_id"], sorted(dataset.symmetric_ids))
    median = lambda x: float(np.median(x)) if x.size else float("nan")
    errors = {
        "median_rotation_error_deg_nonsymmetric": median(test["rotation_error"][final_row][nonsym]),
        "median_translation_error_m": median(test["translation_error"][final_row][found]),
    }
    results["mean"] = mean
    results["mean_by_type"] = by_type
    results["final_stage"] = final
    results.update(errors)
    results.update(seconds)
    points = config.test_model_points or config.num_model_points
    icp = (
        f"; ICP: {config.test_icp_iterations} point-to-point iterations against the observed cloud"
        if config.test_icp_iterations
        else ""
    )
    text = "\n".join(
        [
            "# ctxpose-jax training report",
            "",
            f"Mode `{config.mode}`, encoder `{config.encoder}`, data `{config.data}` ({config.data_dir}), "
            f"{config.steps} steps of {config.batch_size}. Lost detections count as failures. "
            f"Errors on {points} model points per instance{icp}.",
            "",
            *rows,
            "",
            f"mean {100 * mean[final]:.1f} % (symmetric {100 * by_type['symmetric'][final]:.1f} %, non-symmetric "
            f"{100 * by_type['nonsymmetric'][final]:.1f} %; ADD(-S) < 0.1 d, {final_title}, "
            f"mean over objects, held-out split '{config.test_split}')",
            "",
            f"Median errors, {final_title} (found instances): rotation "
            f"{errors['median_rotation_error_deg_nonsymmetric']:.1f} degrees (non-symmetric objects), translation "
            f"{100 * errors['median_translation_error_m']:.2f} cm.",
            "",
            f"Training {seconds['train_seconds'] / 60:.1f} min, evaluation {seconds['eval_seconds'] / 60:.1f} min; "
            f"inference {1000 * seconds['inference_seconds_per_instance']:.1f} ms per object "
            f"(batches of {config.batch_size}, {max(config.test_iterations)} iterations"
            f"{', and ICP' if config.test_icp_iterations else ''}).",
            "",
        ]
    )
    return text, results


def train_and_evaluate(config: TrainConfig, workdir) -> dict:
    """Trains (resuming from ``workdir`` if it holds a checkpoint), evaluates on the
    test split and writes the report. Returns the results dictionary."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "config.json").write_text(json.dumps(config._asdict(), indent=2))
    train_ds, val_ds, test_ds = load_datasets(config)
    if config.progress:
        print(train_ds.describe())
    if train_ds.object_ids != test_ds.object_ids:
        raise ValueError(f"train objects {train_ds.object_ids} and test objects {test_ds.object_ids} differ")
    model_config = ModelConfig(
        len(train_ds.object_ids),
        config.encoder,
        config.mode,
        config.centre_points,
        config.dense_coordinates,
        layers.resolve_compute_dtype(config.compute_dtype),
    )
    model = pose_model(model_config)
    pipe = _pipeline(config, augment=True)
    example = next(_batches_of(train_ds, config, config.batch_size, 0))[1]
    params = model.init(
        jax.random.PRNGKey(config.seed),
        PoseBatch(example.image, example.points, example.choose, example.obj, example.symmetric),
    )
    state = steps.init_state(params, config.mode, config.seed + 1)
    curriculum = _Curriculum(config, TYPES[config.mode])
    latest, best = _manager(workdir / "checkpoints" / "latest"), _manager(workdir / "checkpoints" / "best")
    meta = {"loader_position": 0, "history": [], "nonfinite_skipped": 0, "train_seconds": 0.0}
    if latest.latest_step() is not None:
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _state_tree(state))
        restored = latest.restore(
            latest.latest_step(),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()),
        )
        tree, meta = restored["state"], restored["meta"]
        state = steps.TrainState(tree["step"], tree["params"], tree["opt_state"], tree["rng"])
        curriculum.load(meta["curriculum"])
        print(f"resumed from step {int(state.step)} of {workdir}", flush=True)
    state = steps.set_learning_rates(state, curriculum.learning_rates(config, int(state.step)))
    devices = jax.local_devices()
    if config.batch_size % len(devices):
        raise ValueError(f"batch_size {config.batch_size} must be a multiple of the {len(devices)} local devices")
    mesh = jax.make_mesh((len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    state = jax.device_put(state, NamedSharding(mesh, P()))
    sym_arrays = tuple(jnp.asarray(a) for a in train_ds.symmetry_arrays(config.sym_disc_step))
    compiled: dict[tuple[bool, bool], Any] = {}

    def step_fn(estimator_on: bool, refiner_on: bool):
        key = (estimator_on, refiner_on)
        if key not in compiled:
            compiled[key] = jax.jit(
                functools.partial(
                    steps.train_step,
                    model=model,
                    config=model_config,
                    symmetric_loss=config.symmetric_loss,
                    train_estimator=estimator_on,
                    train_refiner=refiner_on,
                    refine_iterations=config.refine_iterations,
                    coordinate_weight=config.coordinate_weight,
                ),
                donate_argnums=0,
            )
        return compiled[key]

    def save(manager, step):
        payload = dict(meta, curriculum=curriculum.to_json())
        manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(_state_tree(state)), meta=ocp.args.JsonSave(payload)),
            force=True,
        )
        manager.wait_until_finished()

    loader = train_ds.loader(
        pipe,
        config.batch_size,
        seed=config.seed,
        position=meta["loader_position"],
        workers=config.loader_workers,
        by_type=config.batches_by_type,
    )
    metrics_file = (workdir / "metrics.jsonl").open("a")
    start_step = int(state.step)
    bar = tqdm(total=config.steps, initial=start_step, desc="training", unit="step", disable=not config.progress)
    started, running = time.perf_counter(), None
    batches = iter(loader)
    step = start_step
    while step < config.steps:
        if (
            config.max_train_minutes
            and (meta["train_seconds"] + time.perf_counter() - started) > 60 * config.max_train_minutes
        ):
            print(f"stopping at step {step}: max_train_minutes {config.max_train_minutes} reached")
            if step > start_step and latest.latest_step() != step:  # a rerun with a larger limit continues here
                meta["train_seconds"] += time.perf_counter() - started
                started = time.perf_counter()
                save(latest, step)
            break
        phases = curriculum.phases()
        batch = jax.device_put(next(batches), NamedSharding(mesh, P("data")))
        state, m = step_fn(bool(np.any(phases.estimator)), bool(np.any(phases.refiner)))(
            state, batch, phases, sym_arrays
        )
        step += 1
        meta["loader_position"] = loader.position
        if not bool(m.finite):
            if config.on_nonfinite == "stop":
                raise FloatingPointError(
                    f"non-finite loss or gradients at step {step}; the parameters were left "
                    f"unchanged (latest checkpoint: {workdir / 'checkpoints' / 'latest'})"
                )
            meta["nonfinite_skipped"] += 1
        loss = float(m.loss)
        running = loss if running is None else 0.95 * running + 0.05 * loss
        bar.set_postfix(loss=f"{running:.4f}", dist=f"{float(m.estimator_distance):.4f}")
        bar.update()
        record = {
            "step": step,
            "loss": loss,
            "estimator_distance": float(m.estimator_distance),
            "refiner_distance": float(m.refiner_distance),
            "lost_total": int(sum(loader.lost.values())),
        }
        if step % config.eval_every == 0 or step == config.steps:
            distances = _validation_distances(model, state.params, val_ds, config, curriculum)
            reset = curriculum.update(config, distances, step)
            state = steps.set_learning_rates(state, curriculum.learning_rates(config, step), tuple(reset))
            val = float(np.mean(list(distances.values()))) if distances else math.inf
            record.update(
                val_distance=val, val_by_type=distances, phases={t: s["refining"] for t, s in curriculum.state.items()}
            )
            if val < curriculum.best_overall:
                curriculum.best_overall = val
                save(best, step)
        elif config.lr_schedule != "constant":
            state = steps.set_learning_rates(state, curriculum.learning_rates(config, step))
        meta["history"].append(record)
        metrics_file.write(json.dumps(record) + "\n")
        metrics_file.flush()
        if step % config.checkpoint_every == 0 or step == config.steps:
            meta["train_seconds"] += time.perf_counter() - started
            started = time.perf_counter()
            save(latest, step)
    bar.close()
    metrics_file.close()
    meta["train_seconds"] += time.perf_counter() - started
    _plot_curves(meta["history"], workdir / "curves.png")

    eval_start = time.perf_counter()
    if best.latest_step() is not None:
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _state_tree(state))
        best_tree = best.restore(
            best.latest_step(),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()),
        )["state"]
        final_params = best_tree["params"]
    else:
        final_params = state.params
    test = evaluate_split(
        model,
        final_params,
        test_ds,
        config,
        max(config.test_iterations),
        config.batch_size,
        config.test_icp_iterations,
        config.test_model_points,
    )
    seconds = {
        "train_seconds": meta["train_seconds"],
        "eval_seconds": time.perf_counter() - eval_start,
        "inference_seconds_per_instance": test["seconds_per_instance"],
        "nonfinite_skipped": meta["nonfinite_skipped"],
        "lost_in_training": dict(loader.lost),
        "lost_instances_in_training": [list(k) + [v] for k, v in sorted(loader.lost_instances.items())],
    }
    text, results = _report(test, test_ds, config, seconds)
    (workdir / "report.md").write_text(text)
    (workdir / "results.json").write_text(json.dumps(results, indent=2))
    # Written beside, then swapped in: a rerun with more steps replaces the model.
    model_dir, staging = workdir / "model", workdir / ".model.new"
    shutil.rmtree(staging, ignore_errors=True)
    checkpoints.save_model(
        staging,
        model_config,
        jax.device_get(final_params),
        {
            "object_ids": train_ds.object_ids,
            "symmetric_ids": sorted(train_ds.symmetric_ids),
            "diameters": {str(k): v for k, v in train_ds.diameters.items()},
            "crop_size": config.crop_size,
            "extents": {str(k): visualization.box_extents(v).tolist() for k, v in train_ds.model_vertices.items()},
            "num_points": config.num_points,
            "image_normalisation": "reference" if config.reference_normalisation else "imagenet",
        },
    )
    shutil.rmtree(model_dir, ignore_errors=True)
    staging.rename(model_dir)
    if config.progress:
        print(text)
    return results
