"""One object's pose with verified hypotheses against the network's single pose, as the
``Predictor`` runs it: the shipped model (``models/lmo8_renders``) on the shipped frame
(``tests/data/lmo8_synth_frame``, the driller with its visible mask), 2 refinement iterations
and 60 ICP iterations on 2,000 model points. Timed from the prepared sample to the pose (the
networks, ICP and, with verification, the fit scores), alternating rounds, medians.

    python benchmarks/verification_benchmark.py [--rounds 5] [--repeats 10]
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import cv2

from ctxpose_jax.data import dataset
from ctxpose_jax.inference.predictor import Predictor
from ctxpose_jax.io import checkpoints
from ctxpose_jax.io.frames import read_camera
from ctxpose_jax.pose.verification import VerificationConfig

import common

ROOT = pathlib.Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests" / "data" / "lmo8_synth_frame"
OBJECT = 8  # the driller


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    rgb = dataset.read_image(FRAME / "rgb.png", cv2.IMREAD_COLOR)[..., ::-1].copy()
    K, scale = read_camera(FRAME / "camera.json")
    depth = dataset.read_depth(FRAME / "depth.png", scale, rgb.shape[:2])
    mask = dataset.read_image(FRAME / f"mask_visib_obj_{OBJECT:06d}.png", 0) > 0
    release = ROOT / "models" / "lmo8_renders"
    points = checkpoints.load_model_points(release / "model")
    base = Predictor.load(release, icp_iterations=60, model_points=points)
    settings = [VerificationConfig(hypotheses=k, turns=turns) for k, turns in ((1, False), (5, False), (2, True),
                                                                              (5, True))]  # fmt: skip
    variants = {"single pose": base.replace(verification=None)}
    for v in settings:
        count = v.hypotheses * (4 if v.turns else 1)
        label = f"{count} hypotheses ({v.hypotheses}{' x 4 turns' if v.turns else ''})"
        variants[label + (", the default" if v == VerificationConfig() else "")] = base.replace(verification=v)
    rounds = {name: [] for name in variants}

    def once(predictor):
        start = time.perf_counter()
        _, stages = predictor.predict_with_times(rgb, depth, K, [OBJECT], {OBJECT: mask})
        return 1e3 * (stages.estimation + stages.refinement), 1e3 * (time.perf_counter() - start)

    for predictor in variants.values():
        once(predictor)  # compiles
    for _ in range(args.rounds):
        for name, predictor in variants.items():
            rounds[name].append(statistics.median(once(predictor)[0] for _ in range(args.repeats)))
    base_ms = statistics.median(rounds["single pose"])
    results = {
        name: {"object_ms": statistics.median(r), "rounds_ms": r, "time_vs_single": statistics.median(r) / base_ms}
        for name, r in rounds.items()
    }
    common.save("verification", {"object": OBJECT, "iterations": 2, "icp_iterations": 60, "model_points": 2000,
                                 "rounds": args.rounds, "repeats": args.repeats, "results": results})  # fmt: skip


if __name__ == "__main__":
    main()
