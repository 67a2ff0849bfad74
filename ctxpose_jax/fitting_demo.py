"""A small end-to-end job on procedural objects: geometric pose fitting.

Stands in for the network training job until the synthetic dataset and the
training loop exist. For each object it draws random ground-truth poses, makes a
partial, noisy observed cloud (camera-facing surface samples plus Gaussian
noise), starts from a perturbed pose and refines it with
:func:`ctxpose_jax.fitting.fit_pose_to_cloud`; it reports the ADD(-S) < 0.1 d
accuracy before and after, in ``WORKDIR/report.md`` and ``WORKDIR/results.json``.
"""

from __future__ import annotations

import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ctxpose_jax import fitting, geometry, metrics


def procedural_objects() -> dict[str, tuple[trimesh.Trimesh, bool]]:
    """Two test objects (metres): a non-symmetric block with a knob and a can."""
    block = trimesh.util.concatenate([
        trimesh.creation.box(extents=(0.12, 0.06, 0.04)),
        trimesh.creation.box(extents=(0.03, 0.06, 0.08), transform=trimesh.transformations.translation_matrix((0.045, 0, 0.06))),
        trimesh.creation.icosphere(subdivisions=2, radius=0.02).apply_translation((-0.04, 0.03, 0.03)),
    ])
    can = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=48)
    return {"block": (block, False), "can": (can, True)}


def _random_rotations(rng, n):
    return np.asarray(geometry.quaternion_to_matrix(jnp.asarray(rng.standard_normal((n, 4)), jnp.float32)))


def make_cases(mesh, n_cases, n_cloud, rng, angle_deg, shift_m, noise_m):
    pts, faces = trimesh.sample.sample_surface(mesh, 4000, seed=int(rng.integers(1 << 31)))
    normals = mesh.face_normals[faces]
    model = pts[rng.choice(len(pts), 500, replace=False)]
    R = _random_rotations(rng, n_cases)
    t = np.stack([rng.uniform(-0.1, 0.1, n_cases), rng.uniform(-0.1, 0.1, n_cases), rng.uniform(0.5, 1.2, n_cases)], -1)
    clouds = []
    for k in range(n_cases):
        cam = pts @ R[k].T + t[k]
        facing = np.einsum("ij,ij->i", normals @ R[k].T, cam) < 0
        visible = cam[facing] if facing.sum() >= 50 else cam
        pick = rng.choice(len(visible), n_cloud, replace=len(visible) < n_cloud)
        clouds.append(visible[pick] + rng.normal(0, noise_m, (n_cloud, 3)))
    axis = rng.standard_normal((n_cases, 3))
    dR = np.asarray(geometry.axis_angle_to_matrix(jnp.asarray(axis, jnp.float32), jnp.full(n_cases, np.radians(angle_deg), jnp.float32)))
    direction = rng.standard_normal((n_cases, 3))
    t0 = t + shift_m * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return f32(model), f32(R), f32(t), f32(np.stack(clouds)), f32(dR @ R), f32(t0)


def run(workdir: str | pathlib.Path, n_cases: int = 100, steps: int = 150, seed: int = 0) -> dict:
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows, start = {}, time.perf_counter()
    for name, (mesh, symmetric) in procedural_objects().items():
        model, R, t, clouds, R0, t0 = make_cases(mesh, n_cases, 300, rng, angle_deg=20.0, shift_m=0.02, noise_m=0.0015)
        fitted = jax.jit(jax.vmap(lambda a, b, c: fitting.fit_pose_to_cloud(a, b, c, model, steps)))(R0, t0, clouds)
        error = metrics.adds if symmetric else metrics.add
        diameter = float(np.max(np.linalg.norm(mesh.vertices[:, None] - mesh.vertices[None], axis=-1)))
        before = error(R0, t0, R, t, model)
        after = error(fitted.rotation, fitted.translation, R, t, model)
        rows[name] = {
            "symmetric": symmetric,
            "diameter_m": diameter,
            "accuracy_before": float(metrics.accuracy_below_diameter(before, diameter)),
            "accuracy_after": float(metrics.accuracy_below_diameter(after, diameter)),
            "median_error_before_m": float(jnp.median(before)),
            "median_error_after_m": float(jnp.median(after)),
        }
    seconds = time.perf_counter() - start
    mean = float(np.mean([r["accuracy_after"] for r in rows.values()]))
    lines = [
        "# Geometric pose fitting on procedural objects",
        "",
        f"{n_cases} cases per object, initial error 20 deg and 2 cm, {steps} Adam steps, "
        f"partial clouds with 1.5 mm noise; {seconds:.1f} s in all.",
        "",
        "| object | symmetric | ADD(-S) < 0.1 d before | after | median error after (mm) |",
        "|---|---|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {'yes' if r['symmetric'] else 'no'} | {100 * r['accuracy_before']:.1f} % | "
                     f"{100 * r['accuracy_after']:.1f} % | {1000 * r['median_error_after_m']:.1f} |")
    lines += ["", f"mean {100 * mean:.1f} %", ""]
    (workdir / "report.md").write_text("\n".join(lines))
    results = {"objects": rows, "mean_accuracy_after": mean, "seconds": seconds}
    (workdir / "results.json").write_text(json.dumps(results, indent=2))
    print("\n".join(lines))
    return results
