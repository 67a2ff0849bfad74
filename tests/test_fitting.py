import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax import fitting, fitting_demo, geometry, metrics


def test_fit_recovers_a_perturbed_pose_batched_under_jit():
    rng = np.random.default_rng(0)
    mesh, _ = fitting_demo.procedural_objects()["block"]
    model, R, t, clouds, R0, t0 = fitting_demo.make_cases(mesh, 4, 300, rng, angle_deg=15.0, shift_m=0.02, noise_m=0.001)
    fit = jax.jit(jax.vmap(lambda a, b, c: fitting.fit_pose_to_cloud(a, b, c, model, 150)))
    out = fit(R0, t0, clouds)
    assert out.rotation.shape == (4, 3, 3) and out.losses.shape == (4, 150)
    before = metrics.add(R0, t0, R, t, model)
    after = metrics.add(out.rotation, out.translation, R, t, model)
    assert np.all(np.asarray(after) < 0.004), after
    assert np.all(np.asarray(after) < 0.25 * np.asarray(before))
    assert np.all(np.asarray(out.losses[:, -1]) < np.asarray(out.losses[:, 0]))
    np.testing.assert_allclose(out.rotation @ jnp.swapaxes(out.rotation, -1, -2),
                               np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-5)


def test_demo_job_writes_a_report(tmp_path):
    results = fitting_demo.run(tmp_path, n_cases=8, steps=60, seed=1)
    report = (tmp_path / "report.md").read_text()
    assert any(line.startswith("mean ") for line in report.splitlines())
    assert (tmp_path / "results.json").is_file()
    assert results["objects"]["block"]["accuracy_after"] >= results["objects"]["block"]["accuracy_before"]
