"""Training and evaluation of the pose networks: ``train_and_evaluate(config, workdir)``.

The loop only delegates: :func:`create_train_state`, a restore from the latest
checkpoint (:mod:`ctxpose_jax.io.checkpoints`), then per step the jitted
:func:`ctxpose_jax.pose.training_step.train_step` (state donated), the metrics log, every
``eval.every`` steps a validation that advances the curriculum
(:mod:`ctxpose_jax.training.curriculum`) and keeps the best checkpoint, every
``checkpoint_every`` steps a checkpoint; at the end the test evaluation
(:func:`ctxpose_jax.evaluation.pose_accuracy.evaluate_split`), the report
(:mod:`ctxpose_jax.training.reports`) and the exported model.

Everything needed to resume exactly is checkpointed (orbax, atomic): the
parameters, every optimiser state, the rng, the curriculum and the data loader's
position. ``WORKDIR`` gets ``checkpoints/latest``, ``checkpoints/best`` (lowest
validation distance), ``model/`` (the best parameters, for inference),
``metrics.jsonl``, ``curves.png``, ``report.md`` and ``results.json``.
"""

from __future__ import annotations

import functools
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ctxpose_jax.config import TrainConfig, to_dict
from ctxpose_jax.data import input_pipeline
from ctxpose_jax.evaluation import pose_accuracy
from ctxpose_jax.io import checkpoints
from ctxpose_jax.models import ModelConfig, PoseBatch, PoseModel, pose_model, precision
from ctxpose_jax.models.estimator import OBJECT_TYPES
from ctxpose_jax.pose import training_step
from ctxpose_jax.pose import verification as verification_lib
from ctxpose_jax.training import curriculum, datasets, reports
from ctxpose_jax.training.loop import TrainingLoop
from ctxpose_jax.utils import files, visualization

__all__ = ["train_and_evaluate", "create_train_state", "model_config_for"]


def model_config_for(config: TrainConfig, dataset) -> ModelConfig:
    """``config.model`` for ``dataset``'s objects, its compute dtype resolved for this machine."""
    return config.model._replace(
        num_objects=len(dataset.object_ids), compute_dtype=precision.resolve_compute_dtype(config.model.compute_dtype)
    )


def create_train_state(config: TrainConfig, dataset) -> tuple[ModelConfig, PoseModel, training_step.TrainState]:
    """The model for ``dataset``'s objects and its initial training state."""
    model_config = model_config_for(config, dataset)
    model = pose_model(model_config)
    pipeline = config.pipeline._replace(augment=False)
    # The first instances, unaugmented, padded to a batch: the shapes the networks are built for.
    count = min(config.optim.batch_size, len(dataset))
    samples = [dataset.sample(i, pipeline, np.random.default_rng([0, i])) for i in range(count)]
    samples += [input_pipeline.Lost(0, "padding")] * (config.optim.batch_size - count)
    example = input_pipeline.stack_samples(samples, pipeline)
    params = jax.jit(model.init)(jax.random.PRNGKey(config.seed), PoseBatch.from_batch(example))
    return model_config, model, training_step.init_state(params, model_config.mode, config.seed + 1)


def _state_tree(state: training_step.TrainState) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state, "rng": state.rng}


def _from_tree(state: training_step.TrainState, tree: dict) -> training_step.TrainState:
    return state.replace(step=tree["step"], params=tree["params"], opt_state=tree["opt_state"], rng=tree["rng"])


def _validation_distances(model, params, dataset, config: TrainConfig, schedule: curriculum.Curriculum):
    """The curriculum's measure per type: mean validation distance of the estimate
    (after refinement for types in their refiner phase)."""
    iterations = config.optim.refine_iterations
    pipeline = config.pipeline._replace(augment=False)
    res = pose_accuracy.evaluate_split(model, params, dataset, pipeline, iterations, config.optim.batch_size,
                                    config.seed + 7)  # fmt: skip
    symmetric = np.array([o in dataset.symmetric_ids for o in res["obj_id"]], bool)
    out = {}
    for t, p in zip(schedule.types, schedule.per_type, strict=True):
        sel = ~res["lost"] if t == "shared" else ~res["lost"] & (symmetric if t == "symmetric" else ~symmetric)
        if sel.any():
            out[t] = float(np.mean(res["train_distance"][iterations if p.refining else 0][sel]))
    return out


def _test(model, params, dataset, config: TrainConfig) -> dict:
    """The test split's errors at every reported stage (refinement counts, ICP)."""
    pipeline = config.pipeline._replace(augment=False)
    if config.eval.test_model_points:
        pipeline = pipeline._replace(num_model_points=config.eval.test_model_points)
    iterations = max(config.eval.test_iterations)
    verification = (
        verification_lib.VerificationConfig(hypotheses=config.eval.test_hypotheses)
        if config.eval.test_hypotheses
        else None
    )
    return pose_accuracy.evaluate_split(
        model, params, dataset, pipeline, iterations, config.optim.batch_size, config.seed + 7,
        config.eval.test_icp_iterations, min(config.optim.refine_iterations, iterations), verification,
    )  # fmt: skip


#: surface points of each object a model directory carries (for ICP and the verification of poses)
MODEL_POINTS = 2000


def _model_points(dataset) -> dict:
    """:data:`MODEL_POINTS` vertices of each object's model (metres), the same on every run."""
    rng = np.random.default_rng(0)
    return {o: np.asarray(v)[rng.choice(len(v), MODEL_POINTS, replace=len(v) < MODEL_POINTS)]
            for o, v in sorted(dataset.model_vertices.items())}  # fmt: skip


def _model_metadata(dataset, config: TrainConfig) -> checkpoints.ModelMetadata:
    return checkpoints.ModelMetadata(
        object_ids=tuple(dataset.object_ids),
        symmetric_ids=tuple(sorted(dataset.symmetric_ids)),
        diameters=dict(dataset.diameters),
        extents={k: visualization.box_extents(v) for k, v in dataset.model_vertices.items()},
        crop_size=config.pipeline.crop_size,
        num_points=config.pipeline.num_points,
        image_normalisation="reference" if config.pipeline.reference_normalisation else "imagenet",
    )


def train_and_evaluate(config: TrainConfig, workdir) -> dict:
    """Trains (resuming from ``workdir`` if it holds a checkpoint), evaluates on the
    test split and writes the report. Returns the results dictionary."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    files.write_json_atomically(workdir / "config.json", to_dict(config))
    train_ds, val_ds, test_ds = datasets.open_splits(config.data, config.progress)
    if config.progress:
        print(train_ds.describe())
    if train_ds.object_ids != test_ds.object_ids:
        raise ValueError(f"train objects {train_ds.object_ids} and test objects {test_ds.object_ids} differ")
    optim = config.optim
    model_config, model, state = create_train_state(config, train_ds)
    schedule = curriculum.init_curriculum(OBJECT_TYPES[model_config.mode], optim)
    loop = TrainingLoop(workdir / "checkpoints" / "latest", workdir / "metrics.jsonl", optim.steps,
                        config.checkpoint_every, config.max_train_minutes, config.progress, "training",
                        workdir / "tensorboard" / "pose" if config.tensorboard else None)  # fmt: skip
    best = checkpoints.training_manager(workdir / "checkpoints" / "best")
    meta = {"loader_position": 0, "history": [], "nonfinite_skipped": 0}
    restored = loop.restore(_state_tree(state))
    if restored is not None:
        tree, meta = restored
        state, schedule = _from_tree(state, tree), curriculum.from_json(meta["curriculum"])
        print(f"resumed from step {int(state.step)} of {workdir}", flush=True)
    devices = jax.local_devices()
    if optim.batch_size % len(devices):
        raise ValueError(f"optim.batch_size {optim.batch_size} must be a multiple of the {len(devices)} local devices")
    mesh = jax.make_mesh((len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))

    replicated = NamedSharding(mesh, P())

    def with_rates(state, schedule, step, reset=()):
        rates = curriculum.learning_rates(schedule, optim, step)
        return training_step.set_learning_rates(state, rates, reset, placement=replicated)

    state = jax.device_put(with_rates(state, schedule, int(state.step)), replicated)
    sym_arrays = tuple(jnp.asarray(a) for a in train_ds.symmetry_arrays(optim.sym_disc_step))

    traces = {"train_step": 0}

    def traced_train_step(*args, **kwargs):
        traces["train_step"] += 1  # runs when jit traces: once per compiled program
        return training_step.train_step(*args, **kwargs)

    @functools.cache
    def step_fn(estimator_on: bool, refiner_on: bool):
        return jax.jit(
            functools.partial(
                traced_train_step,
                model=model,
                config=model_config,
                symmetric_loss=optim.symmetric_loss,
                train_estimator=estimator_on,
                train_refiner=refiner_on,
                refine_iterations=optim.refine_iterations,
                coordinate_weight=optim.coordinate_weight,
            ),  # fmt: skip
            donate_argnums=0,
        )

    def save(manager, step):
        state_meta = dict(meta, train_seconds=loop.train_seconds, curriculum=curriculum.to_json(schedule))
        checkpoints.save_state(manager, step, _state_tree(state), state_meta)

    loader = train_ds.loader(config.pipeline, optim.batch_size, seed=config.seed, position=meta["loader_position"],
                             workers=config.loader_workers, by_type=optim.batches_by_type)  # fmt: skip
    batches = iter(loader)
    for step in loop.steps(int(state.step), lambda step: save(loop.manager, step)):
        phases = curriculum.phases(schedule)
        batch = jax.device_put(next(batches), NamedSharding(mesh, P("data")))
        step_function = step_fn(bool(np.any(phases.estimator)), bool(np.any(phases.refiner)))
        state, m = step_function(state, batch, phases, sym_arrays)
        meta["loader_position"] = loader.position
        if not bool(m.finite):
            if optim.on_nonfinite == "stop":
                raise FloatingPointError(
                    f"non-finite loss or gradients at step {step}; the parameters were left "
                    f"unchanged (latest checkpoint: {workdir / 'checkpoints' / 'latest'})"
                )
            meta["nonfinite_skipped"] += 1
        record = {
            "loss": float(m.loss),
            "estimator_distance": float(m.estimator_distance),
            "refiner_distance": float(m.refiner_distance),
            "lost_total": int(sum(loader.lost.values())),
        }
        if step % config.eval.every == 0 or step == optim.steps:
            distances = _validation_distances(model, state.params, val_ds, config, schedule)
            schedule, restart = curriculum.update(schedule, optim, distances, step)
            state = with_rates(state, schedule, step, tuple(restart))
            val = float(np.mean(list(distances.values()))) if distances else math.inf
            record.update(
                val_distance=val,
                val_by_type=distances,
                phases={t: p.refining for t, p in zip(schedule.types, schedule.per_type, strict=True)},
            )
            if val < schedule.best_overall:
                schedule = schedule._replace(best_overall=val)
                save(best, step)
            by_type = ", ".join(f"{t} {100 * d:.2f} cm" for t, d in distances.items())
            loop.write(
                f"step {step}: validation distance {100 * val:.2f} cm ({by_type})"
                + (" best" if val <= schedule.best_overall else "")
            )
        elif optim.lr_schedule != "constant":
            state = with_rates(state, schedule, step)
        meta["history"].append({"step": step, **record})
        if "val_distance" in record:
            reports.plot_curves(meta["history"], workdir / "curves.png")  # the picture follows the run
        loop.record(step, record, {"loss": f"{float(m.loss):.4f}", "dist": f"{float(m.estimator_distance):.4f}"})
        if loop.checkpoint_due(step):
            save(loop.manager, step)
    meta["train_seconds"] = loop.close()
    reports.plot_curves(meta["history"], workdir / "curves.png")

    eval_start = time.perf_counter()
    restored_best = checkpoints.restore_state(best, _state_tree(state))
    final_params = restored_best[0]["params"] if restored_best is not None else state.params
    test = _test(model, final_params, test_ds, config)
    seconds = {
        "train_seconds": meta["train_seconds"],
        "steps_trained": int(state.step),
        "eval_seconds": time.perf_counter() - eval_start,
        "inference_seconds_per_instance": test["seconds_per_instance"],
        "nonfinite_skipped": meta["nonfinite_skipped"],
        # One program per curriculum phase pair; more means something retraced.
        "train_step_programs": traces["train_step"],
        "lost_in_training": dict(loader.lost),
        "lost_instances_in_training": [list(k) + [v] for k, v in sorted(loader.lost_instances.items())],
    }
    text, results = reports.pose_report(test, test_ds, config, seconds)
    (workdir / "report.md").write_text(text)
    files.write_json_atomically(workdir / "results.json", results)
    checkpoints.export_model(workdir / "model", model_config, jax.device_get(final_params),
                             _model_metadata(train_ds, config), model_points=_model_points(train_ds))  # fmt: skip
    if config.progress:
        print(text)
    return results
