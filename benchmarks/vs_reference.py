"""ctxpose-jax against the reference DenseFusion, timed side by side in one process.

    pip install '.[torch]'        # PyTorch, CPU build, beside JAX
    python benchmarks/vs_reference.py --densefusion PATH [--rounds 12] [--calls 4] [--dtypes float32 bfloat16]

``PATH`` is a checkout of github:j96w/DenseFusion kept outside this repository
(nothing of it is copied here or committed). Its ``PoseNet``, ``PoseRefineNet``,
``Loss`` and quaternion helpers are imported from it as they are; its imports that
the timed code does not use (torchvision, PIL) get empty stand-ins, and its CUDA
nearest-neighbour module (used by the symmetric loss) a CPU one written here
(``torch.cdist``), so the reference's symmetric training step is timed with that.

Workloads (the reference's settings: 120 x 120 crops, 500 points, 500 model
points, 13 LineMOD objects, its networks with seeded random weights, which ours
import with :func:`ctxpose_jax.models.densefusion_import.from_densefusion`):

1. **one object's pose**: estimator and 2 refinement iterations. The reference as
   its ``eval_linemod.py`` runs it (eval mode, no gradients, the pose composed in
   NumPy between refiner calls); ours ``jax.jit(estimate_pose)`` in the
   ``densefusion`` and ``context-aware`` modes (the deeper heads start as the
   identity, so the poses are the same), float32 and bfloat16 products, and the
   light encoder (no reference counterpart: its ratio is to the reference's PSPNet).
   The float32 poses must equal the reference's to 1e-4 before anything is timed;
   the bfloat16 difference is reported, and so are the bfloat16 per-point outputs'
   difference to float32 and whether the same point's hypothesis wins (with random
   weights the top confidences differ by ~1e-5, so a tie may break the other way).
2. **a 640 x 480 frame with 6 objects** through :class:`ctxpose_jax.inference.predictor.Predictor`
   (segmentation network, preparation, one batched estimate per object type, 2
   iterations; the masks are the rendered ones, the weights random), against six
   times the reference's one-object time (the reference has no frame pipeline).
3. **one estimator training step** (forward, loss, backward, Adam) per object type:
   B = 1, and the reference's 8 samples accumulated before one update against our
   batch of 8.

Our bfloat16 contestants run by default only where the CPU has AMX-BF16 units
(:func:`ctxpose_jax.models.precision.bfloat16_is_fast`; elsewhere bfloat16 products
are slower than float32 and the library's ``"auto"`` picks float32); ``--dtypes``
chooses.

Rounds alternate the contestants (their order rotating every round); each round
times ``--calls`` calls of each (the frame: half the rounds and calls; the training
steps: a quarter, at least 3 rounds of 1 call); the figure is the median over rounds
of the per-round medians. The CPU must be otherwise idle (other processes under 0.15 of a
core for a second before each workload), or the run stops without a figure.
Results go to ``benchmarks/results/vs_reference.json`` with the machine's
description.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import importlib.machinery
import importlib.util
import os
import pathlib
import statistics
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.io import checkpoints
from ctxpose_jax.models import PoseBatch, densefusion_import, pose_model
from ctxpose_jax.pose import training_step

import common

CROP, POINTS, MODEL_POINTS, OBJECTS = 120, 500, 500, 13
SYMMETRIC_INDEX = 7  #: the reference's LineMOD sym_list is [7, 8] (eggbox, glue)
W = 0.015  #: the reference's confidence regulariser weight


def cpu_busy_cores(seconds: float = 1.0) -> float:
    """Cores' worth of CPU time used by anything over ``seconds`` while this process sleeps."""

    def read():
        fields = [int(x) for x in pathlib.Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
        return sum(fields), fields[3] + fields[4]

    total0, idle0 = read()
    time.sleep(seconds)
    total1, idle1 = read()
    cores = os.cpu_count() or 1
    return cores * (1 - (idle1 - idle0) / max(total1 - total0, 1))


def require_idle(what: str, allow_busy: bool) -> float:
    busy = cpu_busy_cores()
    if busy > 0.15 and not allow_busy:
        raise SystemExit(
            f"{what}: other processes use {busy:.2f} cores; timings would not be comparable. "
            "Stop them (or pass --allow-busy to measure anyway, marked as contended)."
        )
    return busy


def import_reference(path: pathlib.Path):
    """The reference's modules, with stand-ins for what the timed code does not use."""
    import torch

    if not (path / "lib" / "network.py").is_file():
        raise SystemExit(f"{path}: not a DenseFusion checkout (lib/network.py missing)")
    for name in ("torchvision", "torchvision.transforms", "torchvision.utils", "PIL", "PIL.Image"):
        sys.modules.setdefault(name, types.ModuleType(name))
    sys.modules["PIL"].Image = sys.modules["PIL.Image"]

    class NearestNeighbour(torch.nn.Module):
        """1-based index of the nearest reference column for each query column, as the CUDA module."""

        def __init__(self, k):
            super().__init__()
            assert k == 1

        def forward(self, ref, query):
            ref, query = ref[0].T, query[0].T
            out = torch.cat([torch.cdist(q, ref).argmin(1) for q in torch.split(query, 65536)])
            return (out + 1).view(1, 1, -1)

    knn = types.ModuleType("lib.knn.__init__")
    knn.KNearestNeighbor = NearestNeighbour
    sys.modules["lib.knn.__init__"] = knn
    # The checkout's lib/ (a directory without __init__.py) as the package "lib", found from
    # its own folder rather than by putting the checkout on the import path.
    spec = importlib.machinery.ModuleSpec("lib", None, is_package=True)
    spec.submodule_search_locations = [str(path / "lib")]
    sys.modules["lib"] = importlib.util.module_from_spec(spec)
    return tuple(importlib.import_module(f"lib.{name}") for name in ("network", "loss", "transformations"))


def reference_inputs(seed: int, symmetric: bool):
    rng = np.random.default_rng(seed)
    model = (rng.standard_normal((MODEL_POINTS, 3)) * 0.04).astype(np.float32)
    t = np.array([0.02, -0.01, 0.8], np.float32)
    return {
        "img": rng.standard_normal((1, 3, CROP, CROP)).astype(np.float32),
        "points": (rng.standard_normal((1, POINTS, 3)) * 0.03 + t).astype(np.float32),
        "choose": rng.integers(0, CROP * CROP, (1, 1, POINTS)).astype(np.int64),
        "idx": np.array([[SYMMETRIC_INDEX if symmetric else seed % 7]], np.int64),
        "model_points": model[None],
        "target": (model + t)[None],
    }


def reference_pose(estimator, refiner, tf, x, iterations: int = 2):
    """The reference's pose of one object (its eval_linemod.py loop): ``(R, t)``."""
    import torch

    with torch.no_grad():
        points = x["points"]
        pred_r, pred_t, pred_c, emb = estimator(x["img"], points, x["choose"], x["idx"])
        pred_r = pred_r / torch.norm(pred_r, dim=2, keepdim=True)
        best = int(torch.argmax(pred_c[0, :, 0]))
        r = pred_r[0, best].numpy()
        t = (points[0, best] + pred_t[0, best]).numpy()
        for _ in range(iterations):
            pose = tf.quaternion_matrix(r)
            pose[:3, 3] = t
            R = torch.from_numpy(pose[:3, :3].astype(np.float32))[None]
            local = torch.bmm(points - torch.from_numpy(t.astype(np.float32)).view(1, 1, 3), R)
            dr, dt = refiner(local, emb, x["idx"])
            dr = dr.view(-1) / torch.norm(dr)
            delta = tf.quaternion_matrix(dr.numpy())
            delta[:3, 3] = dt.view(-1).numpy()
            pose = pose @ delta
            t = pose[:3, 3].copy()
            pose[:3, 3] = 0
            r = tf.quaternion_from_matrix(pose, True)
        return tf.quaternion_matrix(r)[:3, :3], t


def reference_train_step(estimator, criterion, optimiser, x, accumulate: int):
    """``accumulate`` forward / backward passes, then one Adam update (the reference's loop)."""
    for _ in range(accumulate):
        pred_r, pred_t, pred_c, _ = estimator(x["img"], x["points"], x["choose"], x["idx"])
        loss, _, _, _ = criterion(
            pred_r, pred_t, pred_c, x["target"], x["model_points"], x["idx"], x["points"], W, False
        )
        loss.backward()
    optimiser.step()
    optimiser.zero_grad()
    return loss.item()


def our_batch(x, symmetric: bool, k: int = 1) -> PoseBatch:
    return PoseBatch(
        jnp.asarray(np.repeat(x["img"].transpose(0, 2, 3, 1), k, 0)),
        jnp.asarray(np.repeat(x["points"], k, 0)),
        jnp.asarray(np.repeat(x["choose"][:, 0].astype(np.int32), k, 0)),
        jnp.asarray(np.repeat(x["idx"][:, 0].astype(np.int32), k, 0)),
        jnp.full((k,), symmetric),
    )


def our_train_batch(x, symmetric: bool, k: int):
    from ctxpose_jax.data import input_pipeline as ip

    b = our_batch(x, symmetric, k)
    t = np.asarray(x["target"][0] - x["model_points"][0]).mean(0)
    return ip.Batch(
        np.asarray(b.image),
        np.asarray(b.points),
        np.asarray(b.choose),
        np.repeat(x["model_points"], k, 0),
        np.repeat(x["target"], k, 0),
        np.tile(np.eye(3, dtype=np.float32), (k, 1, 1)),
        np.tile(t.astype(np.float32), (k, 1)),
        np.asarray(b.obj),
        np.asarray(b.symmetric),
        np.ones(k, bool),
    )


def alternate(contestants: dict, rounds: int, calls: int, settle: float = 0.5) -> dict:
    """Median ms per call of each contestant over ``rounds`` rounds of ``calls`` calls.

    Before each contestant's calls the process sleeps ``settle`` seconds: thread pools
    (PyTorch's OpenMP, XLA's) keep spinning for a while after their last work, and
    would otherwise take cores from whichever contestant comes next."""
    for fn in contestants.values():
        fn()  # warm (compiled, allocated)
    per_round = {name: [] for name in contestants}
    names = list(contestants)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            time.sleep(settle)
            times = []
            for _ in range(calls):
                start = time.perf_counter()
                contestants[name]()
                times.append(1e3 * (time.perf_counter() - start))
            per_round[name].append(statistics.median(times))
    return {n: {"median_ms": statistics.median(v), "rounds_ms": v} for n, v in per_round.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--densefusion", required=True, type=pathlib.Path, help="a checkout of j96w/DenseFusion")
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--calls", type=int, default=4)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)), help="PyTorch's threads")
    parser.add_argument("--allow-busy", action="store_true", help="measure even when the CPU is not idle")
    parser.add_argument("--skip", nargs="*", default=[], choices=["pose", "frame", "train"])
    parser.add_argument(
        "--dtypes",
        nargs="+",
        choices=["float32", "bfloat16"],
        help="our compute dtypes to time (default: float32, and bfloat16 where the CPU has BF16 units)",
    )
    args = parser.parse_args(argv)
    from ctxpose_jax.models.precision import bfloat16_is_fast

    dtypes = args.dtypes or ["float32", *(["bfloat16"] if bfloat16_is_fast() else [])]
    import torch

    torch.set_num_threads(args.threads)
    network, loss_lib, tf = import_reference(args.densefusion.resolve())
    torch.manual_seed(0)
    estimator, refiner = network.PoseNet(POINTS, OBJECTS), network.PoseRefineNet(POINTS, OBJECTS)
    state = lambda m: {k: v.detach().numpy().copy() for k, v in m.state_dict().items()}
    to_torch = lambda x: {k: torch.from_numpy(v) for k, v in x.items()}
    results = {"settings": {"crop": CROP, "points": POINTS, "model_points": MODEL_POINTS, "objects": OBJECTS}}
    results["settings"].update(
        rounds=args.rounds, calls=args.calls, torch=torch.__version__, threads=args.threads, dtypes=dtypes
    )
    busy = {}
    ours = {}
    for mode in ("densefusion", "context-aware"):
        config, params = densefusion_import.from_densefusion(state(estimator), state(refiner), mode)
        # On the device once: NumPy arguments would be copied in at every call.
        ours[mode] = (config, jax.device_put(params))

    if "pose" not in args.skip:
        estimator.eval(), refiner.eval()
        x = reference_inputs(0, symmetric=False)
        xt = to_torch(x)
        R_ref, t_ref = reference_pose(estimator, refiner, tf, xt)
        batch = our_batch(x, False)
        contestants = {"reference": lambda: reference_pose(estimator, refiner, tf, xt)}
        parity, per_point = {}, {}
        for mode, dtype in [(m, d) for m in ("densefusion", "context-aware") for d in dtypes]:
            config, params = ours[mode]
            config = config._replace(compute_dtype=dtype)
            fn = jax.jit(pose_model(config).estimate_pose, static_argnums=2)
            out = fn(params, batch, 2)
            error = max(
                float(np.abs(np.asarray(out.rotations[-1, 0]) - R_ref).max()),
                float(np.abs(np.asarray(out.translations[-1, 0]) - t_ref).max()),
            )
            parity[f"{mode} {dtype}"] = error
            if dtype == "float32" and error > 1e-4:
                raise SystemExit(f"ours ({mode}) and the reference disagree by {error:.2e}: not timing")
            if dtype == "bfloat16":
                # With random weights the top confidences differ by ~1e-5, so bfloat16
                # may pick another point's hypothesis: the per-point outputs say more.
                f32_out = pose_model(config._replace(compute_dtype="float32")).estimate(params, batch)
                bf16_out = jax.jit(pose_model(config).estimate)(params, batch)
                per_point[f"{mode} {dtype}"] = {
                    "max_abs_difference": max(
                        float(jnp.abs(getattr(f32_out, k) - getattr(bf16_out, k)).max())
                        for k in ("pred_r", "pred_t", "pred_c")
                    ),
                    "same_hypothesis_chosen": bool(jnp.argmax(f32_out.pred_c[0]) == jnp.argmax(bf16_out.pred_c[0])),
                }
            contestants[f"ours {mode} {dtype}"] = functools.partial(
                lambda f, p: jax.block_until_ready(f(p, batch, 2)), fn, params
            )
        light = ours["densefusion"][0]._replace(encoder="light")
        light_params = pose_model(light).init(jax.random.key(0), batch)
        for dtype in dtypes:
            light_fn = jax.jit(pose_model(light._replace(compute_dtype=dtype)).estimate_pose, static_argnums=2)
            contestants[f"ours light {dtype}"] = functools.partial(
                lambda f: jax.block_until_ready(f(light_params, batch, 2)), light_fn
            )
        busy["pose"] = require_idle("one object's pose", args.allow_busy)
        timed = alternate(contestants, args.rounds, args.calls)
        ref_ms = timed["reference"]["median_ms"]
        for entry in timed.values():
            entry["speedup_over_reference"] = ref_ms / entry["median_ms"]
        results["pose_one_object"] = {
            "timings": timed,
            "max_abs_difference_to_reference": parity,
            "bfloat16_per_point_vs_float32": per_point,
        }
        for name, entry in timed.items():
            print(f"one object's pose, {name}: {entry['median_ms']:.1f} ms ({entry['speedup_over_reference']:.2f}x)")
        print("pose difference to the reference (max |R|, |t| entry):", {k: f"{v:.1e}" for k, v in parity.items()})
        print("bfloat16 per-point outputs vs float32:", per_point)

    if "frame" not in args.skip:
        from end_to_end_benchmark import synthetic_frame

        from ctxpose_jax.inference.predictor import Predictor
        from ctxpose_jax.segmentation import semantic

        frame, masks, object_ids = synthetic_frame(objects=6)
        masks = dict(list(masks.items())[:6])
        seg_config = semantic.SegmenterConfig(len(object_ids))
        size = semantic.network_size(*frame.depth.shape, seg_config.scale)
        seg_params = semantic.network(seg_config).init(jax.random.key(1), np.zeros((1, *size, 3), np.float32))
        metadata = checkpoints.ModelMetadata(tuple(object_ids), (1, 2, 3), crop_size=CROP, num_points=POINTS)
        estimator.eval(), refiner.eval()
        xt = to_torch(reference_inputs(0, symmetric=False))
        contestants = {"reference, one object": lambda: reference_pose(estimator, refiner, tf, xt)}
        for dtype in dtypes:
            config, params = ours["context-aware"]
            predictor = Predictor(
                config._replace(compute_dtype=dtype),
                params,
                metadata,
                (seg_config, seg_params, {"object_ids": object_ids}),
            )

            def run(predictor=predictor):
                labels = predictor.segment(frame.rgb)
                detections = predictor.predict(frame.rgb, frame.depth, frame.K, masks=masks, iterations=2)
                return labels, detections

            contestants[f"ours frame of {len(masks)} objects, {dtype}"] = run
        busy["frame"] = require_idle("frame", args.allow_busy)
        timed = alternate(contestants, max(3, args.rounds // 2), max(2, args.calls // 2))
        one = timed["reference, one object"]["median_ms"]
        for name, entry in timed.items():
            entry["in_reference_one_object_times"] = entry["median_ms"] / one
            print(f"frame: {name}: {entry['median_ms']:.1f} ms ({entry['in_reference_one_object_times']:.2f} x one)")
        results["frame_6_objects"] = {"timings": timed, "objects": len(masks)}

    if "train" not in args.skip:
        estimator.train()
        optimiser = torch.optim.Adam(estimator.parameters(), lr=1e-4)
        criterion = loss_lib.Loss(MODEL_POINTS, [SYMMETRIC_INDEX, SYMMETRIC_INDEX + 1])
        entries = {}
        for symmetric in (False, True):
            kind = "symmetric" if symmetric else "nonsymmetric"
            x = reference_inputs(1, symmetric)
            xt = to_torch(x)
            contestants = {}
            for k in (1, 8):
                contestants[f"reference B={k}"] = functools.partial(
                    reference_train_step, estimator, criterion, optimiser, xt, k
                )
            sym = (jnp.tile(jnp.eye(3), (OBJECTS, 1, 1, 1)), jnp.zeros((OBJECTS, 1, 3)))
            for mode, dtype in [("densefusion", "float32")] + [("context-aware", d) for d in dtypes]:
                config, params = ours[mode]
                config = config._replace(compute_dtype=dtype)
                types_ = 1 if mode == "densefusion" else 2
                phases = training_step.Phases(jnp.full(types_, W), jnp.full(types_, True), jnp.full(types_, False))
                step = jax.jit(
                    functools.partial(training_step.train_step, model=pose_model(config), config=config),
                    donate_argnums=0,
                )
                for k in (1, 8):
                    holder = {"state": training_step.init_state(jax.tree.map(jnp.copy, params), mode, 0)}
                    batch = our_train_batch(x, symmetric, k)

                    def run(step=step, holder=holder, batch=batch, phases=phases):
                        holder["state"], m = step(holder["state"], batch, phases, sym)
                        return jax.block_until_ready(m.loss)

                    contestants[f"ours {mode} {dtype} B={k}"] = run
            busy[f"train_{kind}"] = require_idle(f"training step ({kind})", args.allow_busy)
            # Steps of B = 8 take seconds: fewer rounds and calls keep the run in minutes.
            timed = alternate(contestants, max(3, args.rounds // 4), max(1, args.calls // 4))
            for name, entry in timed.items():
                ref = timed[f"reference B={name.rsplit('B=', 1)[1]}"]["median_ms"]
                entry["speedup_over_reference"] = ref / entry["median_ms"]
                speedup = entry["speedup_over_reference"]
                print(f"training step, {kind}, {name}: {entry['median_ms']:.1f} ms ({speedup:.2f}x)")
            entries[kind] = timed
        results["train_step"] = entries

    results["busy_cores_before"] = busy
    results["contended"] = any(v > 0.15 for v in busy.values())
    common.save("vs_reference", results)


if __name__ == "__main__":
    main()
