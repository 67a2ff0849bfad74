"""One 640 x 480 frame through a segmenter, as ``Predictor.segment`` runs it: the segmenter
trained from scratch (``models/lmo8_renders``'s architecture: widths 12-24-48-96, group
normalisation, scale 0.4) against the one on the pretrained EfficientNet-Lite0 (scale 1,
decoder width 96), from the uint8 image to the final labels (resize, network, softmax at
full size, one region per object). Alternating rounds, medians over rounds.

    python benchmarks/pretrained_segmenter_benchmark.py [--rounds 3] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics

import jax
import numpy as np

from ctxpose_jax.segmentation import semantic

import common

SEGMENTERS = {
    "from scratch (12-24-48-96, group norm, scale 0.4)": semantic.SegmenterConfig(8, 0.4, norm="group"),
    "EfficientNet-Lite0, decoder 96, scale 1": semantic.SegmenterConfig(8, 1.0, backbone="efficientnet-lite0"),
}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    built = {}
    for name, config in SEGMENTERS.items():
        size = semantic.network_size(480, 640, config.scale, semantic.network(config).size_multiple)
        params = semantic.init_params(config, jax.random.PRNGKey(0), size)
        built[name] = (semantic.labeller(params, config), sum(x.size for x in jax.tree.leaves(params)), size)
    timings = {name: [] for name in built}
    for _ in range(args.rounds):
        for name, (label, _, _) in built.items():
            timings[name].append(common.time_call(label, rgb, repeats=args.repeats)["median_ms"])
    base = next(iter(built))
    results = {
        name: {
            "parameters": built[name][1],
            "network_image": list(built[name][2]),
            "frame_ms": statistics.median(rounds),
            "frame_rounds_ms": rounds,
            "time_vs_from_scratch": statistics.median(rounds) / statistics.median(timings[base]),
        }
        for name, rounds in timings.items()
    }
    common.save("pretrained_segmenter", {"frame": [480, 640], "rounds": args.rounds, "results": results})


if __name__ == "__main__":
    main()
