"""Synthetic frame generation at 640x480 with 5 annotated objects (plus distractors).

Throughput of the real writer's frame task (both cores, PNGs and annotations
included) over 40 frames in scenes of 10 (the CLI's default is 20), and a
single-process breakdown: ray casting (with hit points, normals and colours),
amodal masks, shading (table texture, lighting, background), noise (depth
sensor model, colour noise) and writing the PNGs.

    python benchmarks/synth_benchmark.py
"""

from __future__ import annotations

import multiprocessing
import statistics
import tempfile
import time

import cv2
import numpy as np

from ctxpose_jax.lib3d import render
from ctxpose_jax.synth import catalogue, scenes, views, writer

import common


def breakdown(n_frames: int = 10) -> dict:
    cat = catalogue.builtin_catalogue()
    rng = np.random.default_rng(0)
    scene = scenes.sample_scene(cat, rng, scenes.SceneConfig(min_objects=5, max_objects=5))
    cache = {o.obj_id: render.RayTracer(o.mesh) for o in cat}
    stages = {k: [] for k in ("ray_casting", "amodal_masks", "shading", "noise", "writing")}
    K, w, h = scenes.LINEMOD_K, 640, 480
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(n_frames):
            R_wc, t_wc = views.sample_camera(scene, rng)
            t0 = time.perf_counter()
            out = scene.world.render(R_wc, t_wc, K, w, h)
            t1 = time.perf_counter()
            for p in scene.objects:
                render.full_mask(cache[p.obj_id], R_wc @ p.R, R_wc @ p.t + t_wc, p.mesh, K, w, h)
            t2 = time.perf_counter()
            albedo = out.colour.copy()
            table = out.instance == len(scene.objects) + len(scene.clutter) - 1
            albedo[table] = views.table_albedo(((out.point - t_wc) @ R_wc)[table], scene.table_hues)
            rgb = render.shade(out, albedo, np.array([0.2, -0.5, -1.0]), 0.8, 0.3)
            rgb = np.where((out.instance >= 0)[..., None], rgb, views._background(scene.background_seed, h, w))
            t3 = time.perf_counter()
            depth = render.sensor_depth(out, rng)
            rgb8 = np.clip((rgb + rng.normal(0, 0.01, rgb.shape)) * 255, 0, 255).astype(np.uint8)
            t4 = time.perf_counter()
            cv2.imwrite(f"{tmp}/rgb.png", rgb8)
            cv2.imwrite(f"{tmp}/depth.png", depth)
            for k in range(5):
                cv2.imwrite(f"{tmp}/m{k}.png", (out.instance == k).astype(np.uint8) * 255)
                cv2.imwrite(f"{tmp}/v{k}.png", (out.instance == k).astype(np.uint8) * 255)
            t5 = time.perf_counter()
            for key, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                stages[key].append(1e3 * dt)
    medians = {k: statistics.median(v) for k, v in stages.items()}
    medians["total"] = sum(medians.values())
    return medians


def throughput(frames: int = 40, workers: int = 2, frames_per_scene: int = 10) -> dict:
    """Steady-state rate of the writer's frame task (render + write PNGs + annotations)
    in ``workers`` processes, after each has loaded the catalogue."""
    config = writer.GenerationConfig(
        scenes=frames // frames_per_scene,
        frames_per_scene=frames_per_scene,
        scene=scenes.SceneConfig(min_objects=5, max_objects=5),
    )
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp, ctx.Pool(workers, writer._init_worker, (config.objects,)) as pool:
        for scene_id in range(config.scenes + workers):
            for sub in ("rgb", "depth", "mask", "mask_visib", ".frames"):
                (writer.frame_dir(tmp, config, scene_id) / sub).mkdir(parents=True, exist_ok=True)
        warm = [(tmp, config, config.scenes + k, 0) for k in range(workers)]
        pool.map(writer._render_task, warm, chunksize=1)
        tasks = [(tmp, config, s, f) for s in range(config.scenes) for f in range(frames_per_scene)]
        start = time.perf_counter()
        for _ in pool.imap_unordered(writer._render_task, tasks, chunksize=frames_per_scene // 2):
            pass
        seconds = time.perf_counter() - start
    return {
        "frames": frames,
        "workers": workers,
        "seconds": seconds,
        "frames_per_second": frames / seconds,
        "frames_per_scene": frames_per_scene,
        "note": "steady state: workers started and catalogue loaded beforehand",
    }


def main():
    stages = breakdown()
    print("single-process median ms per frame:", {k: round(v, 1) for k, v in stages.items()}, flush=True)
    result = throughput()
    print(f"writer with 2 workers: {result['frames_per_second']:.2f} frames/s", flush=True)
    common.save(
        "synth",
        {
            "width": 640,
            "height": 480,
            "objects_per_frame": 5,
            "embree": render.HAS_EMBREE,
            "breakdown_ms": stages,
            "throughput": result,
        },
    )


if __name__ == "__main__":
    main()
