"""Training end to end on tiny synthetic data: report, checkpoints, exact resume
after SIGKILL, non-finite guard, data parallelism."""

import functools
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tiny_training
from tiny_training import train_command

from ctxpose_jax import config as config_lib
from ctxpose_jax import input_pipeline as ip
from ctxpose_jax import steps
from ctxpose_jax.models import ModelConfig, PoseBatch, pose_model

ROOT = pathlib.Path(__file__).resolve().parents[1]


def final_params(workdir):
    from ctxpose_jax import checkpoints

    _, params, _ = checkpoints.load_model(pathlib.Path(workdir) / "model")
    return params


def test_training_writes_report_checkpoints_and_curves(tiny_pose_run):
    workdir = tiny_pose_run
    report = (workdir / "report.md").read_text()
    assert any(line.startswith("mean ") for line in report.splitlines())
    results = json.loads((workdir / "results.json").read_text())
    assert set(results["mean"]) == {"0", "2", "2+icp"} and results["objects"]
    assert results["final_stage"] == "2+icp" and "ADD(-S) < 0.1 d, 2 it. + ICP" in report
    # New learning rates every step and the refiner's fresh optimiser state kept
    # the step's shardings: one program for each of the two phases.
    assert results["train_step_programs"] == 2
    assert "Errors on 100 model points" in report
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, 13))
    assert all(np.isfinite(r["loss"]) for r in records)
    assert any("val_distance" in r for r in records)
    # The forced refiner start at half the steps trained the refiner.
    assert records[-1]["refiner_distance"] > 0
    assert (workdir / "curves.png").stat().st_size > 1000
    assert (workdir / "checkpoints" / "latest").is_dir() and (workdir / "checkpoints" / "best").is_dir()


def test_exact_resume_after_sigkill(tiny_pose_run, tiny_data_dir, tmp_path):
    command = train_command(tmp_path, tiny_data_dir, *tiny_training.POSE_RUN)
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    latest = tmp_path / "checkpoints" / "latest"
    deadline = time.time() + 600
    while time.time() < deadline:
        done = [p for p in latest.glob("*") if p.name.isdigit()] if latest.is_dir() else []
        if any(int(p.name) >= 4 for p in done) and proc.poll() is None:
            break
        if proc.poll() is not None:
            pytest.fail("training ended before it could be killed: " + proc.stdout.read().decode()[-2000:])
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "model").exists()
    run = tiny_training.train(tmp_path, tiny_data_dir, *tiny_training.POSE_RUN)
    assert "resumed from step" in run.stdout
    a, b = final_params(tiny_pose_run), final_params(tmp_path)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, atol=1e-6, rtol=1e-6)


def tiny_setup(batch_size=4, **model_options):
    rng = np.random.default_rng(0)
    cfg = ip.PipelineConfig(num_points=32, num_model_points=32, crop_size=16)
    samples = []
    for i in range(batch_size):
        model = rng.standard_normal((32, 3)).astype(np.float32) * 0.05
        t = np.array([0.0, 0.0, 0.7], np.float32)
        samples.append(
            ip.Sample(
                rng.standard_normal((16, 16, 3)).astype(np.float32),
                (model + t + rng.normal(0, 0.002, (32, 3))).astype(np.float32),
                rng.integers(0, 256, 32).astype(np.int32),
                model,
                model + t,
                np.eye(3, dtype=np.float32),
                t,
                i % 3,
                i % 2 == 0,
            )
        )
    batch = ip.stack_samples(samples, cfg)
    mc = ModelConfig(3, "light", "context-aware", **model_options)
    model = pose_model(mc)
    params = jax.jit(model.init)(
        jax.random.PRNGKey(0), PoseBatch(batch.image, batch.points, batch.choose, batch.obj, batch.symmetric)
    )
    sym = (jnp.tile(jnp.eye(3), (3, 2, 1, 1)), jnp.zeros((3, 2, 3)))
    phases = steps.Phases(jnp.full(2, 0.015), jnp.array([True, True]), jnp.array([True, True]))
    return mc, model, params, batch, sym, phases


def test_nonfinite_batch_changes_nothing():
    mc, model, params, batch, sym, phases = tiny_setup()
    state = steps.init_state(params, mc.mode, 0)
    step = jax.jit(functools.partial(steps.train_step, model=model, config=mc, train_refiner=True))
    good_state, good = step(state, batch, phases, sym)
    assert bool(good.finite) and int(good_state.step) == 1
    points = batch.points.copy()
    points[0, 0, 0] = np.nan
    bad_batch = batch._replace(points=points)
    new_state, bad = step(good_state, bad_batch, phases, sym)
    assert not bool(bad.finite)
    for x, y in zip(jax.tree.leaves(new_state.params), jax.tree.leaves(good_state.params)):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(jax.tree.leaves(new_state.opt_state), jax.tree.leaves(good_state.opt_state)):
        np.testing.assert_array_equal(x, y)


def test_frozen_groups_keep_parameters_and_optimiser_state():
    mc, model, params, batch, sym, phases = tiny_setup()
    state = steps.init_state(params, mc.mode, 0)
    # Symmetric type refining, non-symmetric type still in its estimator phase.
    phases = steps.Phases(jnp.full(2, 0.015), jnp.array([False, True]), jnp.array([True, False]))
    step = jax.jit(functools.partial(steps.train_step, model=model, config=mc, train_refiner=True))
    new_state, m = step(state, batch, phases, sym)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert same(new_state.params["heads"]["symmetric"], params["heads"]["symmetric"])
    assert same(new_state.params["refiners"]["nonsymmetric"], params["refiners"]["nonsymmetric"])
    assert not same(new_state.params["heads"]["nonsymmetric"], params["heads"]["nonsymmetric"])
    assert not same(new_state.params["refiners"]["symmetric"], params["refiners"]["symmetric"])
    assert not same(new_state.params["trunk"], params["trunk"])


@pytest.mark.parametrize(
    "symmetric_loss,options",
    [("nearest", {}), ("symmetry_aware", {}), ("nearest", {"centre_points": True, "dense_coordinates": True})],
)
def test_step_reduces_the_loss_on_a_fixed_batch(symmetric_loss, options):
    mc, model, params, batch, sym, phases = tiny_setup(**options)
    state = steps.init_state(params, mc.mode, 0)
    state = steps.set_learning_rates(state, {g: 1e-3 for g in steps.param_groups(mc.mode)})
    phases = phases._replace(refiner=jnp.array([False, False]))
    step = jax.jit(
        functools.partial(steps.train_step, model=model, config=mc, symmetric_loss=symmetric_loss), donate_argnums=0
    )
    losses = []
    for _ in range(15):
        state, m = step(state, batch, phases, sym)
        losses.append(float(m.loss))
    assert losses[-1] < 0.7 * losses[0], losses


def test_eval_step_appends_icp_from_the_chosen_refinement_stage():
    from ctxpose_jax import fitting

    mc, model, params, batch, sym, phases = tiny_setup()
    plain = jax.jit(functools.partial(steps.eval_step, model=model, iterations=2))(params, batch)
    with_icp = jax.jit(functools.partial(steps.eval_step, model=model, iterations=2, icp_iterations=4, icp_from=1))(
        params, batch
    )
    assert plain["add"].shape == (3, 4) and with_icp["add"].shape == (4, 4)
    np.testing.assert_allclose(with_icp["add"][:3], plain["add"], rtol=1e-5, atol=1e-6)
    icp = jax.vmap(lambda R, t, c, m: fitting.icp(R, t, c, m, 4))
    direct = icp(plain["R"][1], plain["t"][1], batch.points, batch.model_points)
    np.testing.assert_allclose(with_icp["R"][3], direct.rotation, atol=1e-5)
    np.testing.assert_allclose(with_icp["t"][3], direct.translation, atol=1e-6)
    with pytest.raises(ValueError, match="icp_from"):
        steps.eval_step(params, batch, model=model, iterations=2, icp_iterations=4, icp_from=3)


DATA_PARALLEL = textwrap.dedent("""
    import functools, json, sys
    import jax, jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec as P
    sys.path.insert(0, {tests!r})
    from test_train import tiny_setup, loss_and_kernel_sum
    from ctxpose_jax import steps
    mc, model, params, batch, sym, phases = tiny_setup()
    step = jax.jit(functools.partial(steps.train_step, model=model, config=mc, train_refiner=True))
    mesh = jax.make_mesh((2,), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=jax.devices()[:2])
    state = jax.device_put(steps.init_state(params, mc.mode, 0), NamedSharding(mesh, P()))
    b = jax.device_put(batch, NamedSharding(mesh, P("data")))
    out = {{"devices": len(b.points.sharding.device_set), "values": loss_and_kernel_sum(*step(state, b, phases, sym))}}
    print(json.dumps(out))
""")


def loss_and_kernel_sum(new_state, metrics):
    return [float(metrics.loss), float(jnp.sum(new_state.params["trunk"]["params"]["fusion"]["conv5"]["kernel"]))]


def test_data_parallel_matches_one_device(tmp_path):
    mc, model, params, batch, sym, phases = tiny_setup()
    step = jax.jit(functools.partial(steps.train_step, model=model, config=mc, train_refiner=True))
    one_device = loss_and_kernel_sum(*step(steps.init_state(params, mc.mode, 0), batch, phases, sym))
    script = tmp_path / "dp.py"
    script.write_text(DATA_PARALLEL.format(tests=str(ROOT / "tests")))
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    np.testing.assert_allclose(out["values"], one_device, rtol=1e-4)


def test_config_overrides():
    c = config_lib.TrainConfig()
    c = config_lib.parse_override(c, "optim.steps=10")
    c = config_lib.parse_override(c, "model.mode=densefusion")
    c = config_lib.parse_override(c, "optim.learning_rate=1")
    c = config_lib.parse_override(c, "eval.test_iterations=(0, 4)")
    c = config_lib.parse_override(c, "seed=3")
    assert (c.optim.steps, c.model.mode, c.optim.learning_rate, c.eval.test_iterations, c.seed) == (
        10, "densefusion", 1.0, (0, 4), 3,
    )  # fmt: skip
    assert c.model.encoder == config_lib.TrainConfig().model.encoder  # the rest of the part is kept
    with pytest.raises(ValueError, match="unknown config field 'optim.stepz'"):
        config_lib.parse_override(c, "optim.stepz=1")
    with pytest.raises(ValueError, match="unknown config field 'steps'; did you mean optim.steps or segmenter.steps"):
        config_lib.parse_override(c, "steps=1")
    with pytest.raises(ValueError, match="optim.steps must be a int"):
        config_lib.parse_override(c, "optim.steps=ten")
    with pytest.raises(ValueError, match="pipeline.augment must be True or False"):
        config_lib.parse_override(c, "pipeline.augment=1")
    nested = config_lib.to_dict(c)
    assert nested["optim"]["steps"] == 10 and nested["model"]["mode"] == "densefusion"


def test_training_states_of_another_format_are_refused_clearly(tmp_path):
    from ctxpose_jax import checkpoints

    manager = checkpoints.training_manager(tmp_path / "latest")
    state = {"step": jnp.zeros((), jnp.int32), "params": {"w": jnp.ones(3)}}
    checkpoints.save_state(manager, 1, state, {"history": []})
    restored, meta = checkpoints.restore_state(manager, state)
    np.testing.assert_array_equal(restored["params"]["w"], np.ones(3))
    assert meta["history"] == []
    # A state written before the format was recorded (an older release).
    args = checkpoints.ocp.args
    manager.save(2, args=args.Composite(state=args.StandardSave(state), meta=args.JsonSave({"history": []})))
    manager.wait_until_finished()
    with pytest.raises(ValueError, match="step 2 is a training state of format 1.*train in a new workdir"):
        checkpoints.restore_state(manager, state)


def test_every_config_loads_and_the_randomised_one_is_the_sim_to_real_base_recipe(monkeypatch):
    import train as train_script

    names = sorted(p.stem for p in (ROOT / "configs").glob("*.py") if p.stem != "__init__")
    assert {"demo", "lmo8_synth", "lmo8_synth_randomised"} <= set(names)
    configs = {name: train_script.load_config(name) for name in names}
    assert all(isinstance(c, config_lib.TrainConfig) for c in configs.values())
    # The docs' claim that the config's segmenter stage reproduces the base recipe's row.
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    import sim_to_real

    base = sim_to_real.variant_config("randomised_groupnorm")
    randomised = configs["lmo8_synth_randomised"]
    assert (randomised.data, randomised.segmenter, randomised.seed) == (base.data, base.segmenter, base.seed)
