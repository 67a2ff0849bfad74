"""End-to-end time per frame: segmentation + every object's pose, 2 and 10 refinement iterations.

    python benchmarks/end_to_end_benchmark.py [--repeats 7]

A 640 x 480 synthetic frame of the built-in objects (rendered here, nothing read
from disk) goes through :class:`ctxpose_jax.inference.predictor.Predictor`: the segmenter
(timed on its network; its untrained output would find random regions, so the
objects' masks are then the rendered ones and every object is present),
preparation, estimation and refinement, all objects in one batched call. For the
full encoder (PSPNet, 120 x 120 crops, 500 points, the reference's setting) and
the light one (64 x 64, 256 points, the demo's). Weights are random: the time does
not depend on them.

Batching: the pose networks for ``n`` objects in one call (padded to a power of
two, as the Predictor does) against ``n`` one-object calls, n = 1, 2, 4, 8, 16;
batching stops paying beyond the ``n`` with the lowest time per object.
"""

from __future__ import annotations

import argparse
import statistics

import jax
import numpy as np

from ctxpose_jax.inference.predictor import Predictor
from ctxpose_jax.io import checkpoints
from ctxpose_jax.models import ModelConfig, PoseBatch, pose_model
from ctxpose_jax.segmentation import semantic

import common

SETTINGS = {"pspnet": {"crop_size": 120, "num_points": 500}, "light": {"crop_size": 64, "num_points": 256}}


def synthetic_frame(objects: int = 6, seed: int = 3):
    """``(Frame, {obj_id: visible mask}, object ids)`` of a rendered scene."""
    from ctxpose_jax.data.input_pipeline import Frame
    from ctxpose_jax.synth import catalogue, scenes, views

    objs = catalogue.builtin_catalogue()
    rng = np.random.default_rng(seed)
    while True:
        scene = scenes.sample_scene(objs, rng, scenes.SceneConfig(min_objects=objects, max_objects=objects))
        rendered = views.render_frame(scene, views.sample_camera(scene, rng), rng)
        masks = {g["obj_id"]: m for g, m in zip(rendered.gt, rendered.masks_visib, strict=True) if m.sum() > 200}
        if len(masks) >= objects - 1:
            frame = Frame(rendered.rgb, rendered.depth.astype(np.float32) * 1e-3, scenes.LINEMOD_K, "benchmark")
            return frame, masks, [o.obj_id for o in objs]


def median_ms(fn, repeats):
    return common.time_call(fn, repeats=repeats, warmup=1)["median_ms"]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    frame, masks, object_ids = synthetic_frame()
    seg_config = semantic.SegmenterConfig(len(object_ids))
    size = semantic.network_size(*frame.depth.shape, seg_config.scale)
    seg_params = semantic.network(seg_config).init(jax.random.key(1), np.zeros((1, *size, 3), np.float32))
    results = {"frame_objects": len(masks)}
    for encoder, setting in SETTINGS.items():
        config = ModelConfig(len(object_ids), encoder, "context-aware")
        model = pose_model(config)
        s, n = setting["crop_size"], setting["num_points"]
        dummy = PoseBatch(
            np.zeros((1, s, s, 3), np.float32),
            np.zeros((1, n, 3), np.float32),
            np.zeros((1, n), np.int32),
            np.zeros(1, np.int32),
            np.zeros(1, bool),
        )
        params = model.init(jax.random.key(0), dummy)
        metadata = checkpoints.ModelMetadata(tuple(object_ids), (1, 2, 3), **setting)
        predictor = Predictor(config, params, metadata, (seg_config, seg_params, {"object_ids": object_ids}))
        seg_ms = median_ms(lambda: predictor.segment(frame.rgb), args.repeats)
        for iterations in (2, 10):
            stages = []
            predictor.predict_with_times(frame.rgb, frame.depth, frame.K, masks=masks, iterations=iterations)
            for _ in range(args.repeats):
                stages.append(
                    predictor.predict_with_times(frame.rgb, frame.depth, frame.K, masks=masks, iterations=iterations)[1]
                )
            entry = {
                name: 1e3 * statistics.median(getattr(t, name) for t in stages)
                for name in ("preparation", "estimation", "refinement")
            }
            entry["segmentation"] = seg_ms
            entry["total_ms"] = sum(entry.values())
            entry["per_object_ms"] = (entry["total_ms"] - seg_ms) / len(masks)
            results[f"{encoder}_{iterations}it"] = entry
            print(
                f"{encoder}, {iterations} it., {len(masks)} objects: "
                + ", ".join(f"{k} {v:.1f} ms" for k, v in entry.items()),
                flush=True,
            )
        # Batching: one call for n objects against n calls for one.
        estimate = jax.jit(model.estimate_pose, static_argnums=2)
        rng = np.random.default_rng(0)
        batching, single = {}, None
        for k in (1, 2, 4, 8, 16):
            batch = PoseBatch(
                rng.standard_normal((k, s, s, 3)).astype(np.float32),
                (rng.standard_normal((k, n, 3)) * 0.03 + [0, 0, 0.8]).astype(np.float32),
                rng.integers(0, s * s, (k, n)).astype(np.int32),
                (np.arange(k) % len(object_ids)).astype(np.int32),
                np.arange(k) % 3 == 0,
            )
            batched = median_ms(lambda: jax.block_until_ready(estimate(params, batch, 2)), args.repeats)
            single = batched if k == 1 else single  # the one-object call, measured at k = 1
            batching[k] = {
                "batched_ms": batched,
                "per_object_batched_ms": batched / k,
                "sequential_ms": single * k,
                "sequential_over_batched": single * k / batched,
            }
            print(
                f"{encoder} batching n={k}: {batched / k:.1f} ms/object batched, {single:.1f} alone "
                f"({single * k / batched:.2f}x)",
                flush=True,
            )
        best = min(batching, key=lambda k: batching[k]["per_object_batched_ms"])
        results[f"{encoder}_batching"] = {
            "by_objects": batching,
            "fastest_per_object_at": best,
            "best_speedup_over_one_object_calls": batching[best]["sequential_over_batched"],
        }
        print(
            f"{encoder}: fastest per object at n = {best} ({batching[best]['sequential_over_batched']:.2f}x one-object "
            f"calls); larger batches stop paying",
            flush=True,
        )
    common.save(
        "end_to_end",
        {
            "workload": "640x480 frame: segmenter (scale 0.4) + all objects, context-aware, "
            "2 / 10 refinement iterations",
            "settings": SETTINGS,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
