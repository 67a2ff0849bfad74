"""The time of a frame's parts on this machine: the pretrained backbone beside PyTorch's forward
of the same weights, the segmenter's labeller, the segmenter's training step, and the whole
frame through the ``Predictor``. Alternating rounds, medians over rounds.

    pip install '.[torch]'   # PyTorch's side; without it only ours is timed
    python benchmarks/frame_speed.py [--rounds 3] [--repeats 10]

- backbone: EfficientNet-Lite0 from the uint8-scaled 640 x 480 image to block 15 (the outputs
  at strides 4, 8, 16 and 32 the segmenter reads), ours under ``jit`` against
  ``efficientnet_lite_pytorch``'s network loaded from the same ``.pth`` (``torch.inference_mode``,
  2 threads, its batch norm unfolded), with the largest difference of their features;
- labeller: the shipped segmenter (``models/lmo8_renders``), uint8 RGB to final labels;
- training step: one step of that segmenter as it was trained (frozen backbone, 4 crops of
  256 x 320);
- frame: the shipped frame (``tests/data/lmo8_synth_frame``) through ``Predictor.predict_with_times``
  with the segmenter's own masks, 2 refinement iterations and 60 ICP iterations, verified (the
  default) and with the single pose; and all 8 objects of the model estimated (the frame's 5
  visible masks, the other 3 objects given the masks of the first three) with the segmenter
  timed beside them.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ctxpose_jax.inference.predictor import Predictor
from ctxpose_jax.io.frames import read_frame as read_rgbd_frame
from ctxpose_jax.io.frames import read_masks
from ctxpose_jax.models import efficientnet
from ctxpose_jax.segmentation import semantic

import common

ROOT = pathlib.Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests" / "data" / "lmo8_synth_frame"
RELEASE = ROOT / "models" / "lmo8_renders"
BLOCKS = efficientnet.feature_blocks("lite0")


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - start))
    return statistics.median(times)


def torch_backbone():
    """PyTorch's forward of the same ``.pth`` to block 15, or None without the torch extra."""
    try:
        import torch
        from efficientnet_lite_pytorch import EfficientNet
    except ImportError:
        return None
    torch.set_num_threads(2)
    net = EfficientNet.from_pretrained("efficientnet-lite0", weights_path=str(efficientnet.weights_file("lite0")))
    net.eval()

    @torch.inference_mode()
    def forward(x):
        x = net._swish(net._bn0(net._conv_stem(x)))
        features = []
        for i, block in enumerate(net._blocks[: BLOCKS[-1] + 1]):
            x = block(x)
            if i in BLOCKS:
                features.append(x)
        return features

    return lambda image: forward(torch.from_numpy(np.ascontiguousarray(image.transpose(0, 3, 1, 2))))


def read_frame():
    frame = read_rgbd_frame(FRAME / "rgb.png", FRAME / "depth.png", FRAME / "camera.json")
    return frame.rgb, frame.depth, frame.K, read_masks(FRAME)


def segmenter_step(config, params):
    """One training step of the segmenter as the release trained it (frozen backbone, 4 crops
    of 256 x 320, Adam), compiled: ``segmentation.training_step.train_step``."""
    import functools

    import optax

    from ctxpose_jax.segmentation import training_step

    trainable, frozen = training_step.split_trainable(params, 0)
    state = training_step.init_state(trainable, optax.adam(1e-3))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.standard_normal((4, 256, 320, 3)), jnp.float32)
    labels = jnp.asarray(rng.integers(0, config.num_objects + 1, (4, 256, 320)), jnp.int32)
    weights = jnp.ones(config.num_objects + 1, jnp.float32)
    step = jax.jit(functools.partial(training_step.train_step, net=semantic.network(config), class_weights=weights))
    return lambda: jax.block_until_ready(step(state, images, labels, frozen))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    rgb, depth, K, masks = read_frame()

    params = efficientnet.pretrained_params("lite0")
    net = efficientnet.EfficientNetLite("lite0", outputs=BLOCKS)
    ours = jax.jit(lambda x: net.apply(params, x))
    image = np.asarray(efficientnet.normalise(rgb[None]))
    theirs = torch_backbone()
    parts = {"backbone, ours": lambda: jax.block_until_ready(ours(image))}
    difference = None
    if theirs is not None:
        parts["backbone, PyTorch"] = lambda: theirs(image)
        pairs = zip(ours(image), theirs(image), strict=True)
        difference = max(float(np.abs(np.asarray(a) - b.numpy().transpose(0, 2, 3, 1)).max()) for a, b in pairs)

    predictor = Predictor.load(RELEASE, icp_iterations=60)
    single = predictor.replace(verification=None)
    seg_config, seg_params = predictor.segmenter[0], predictor.segmenter[1]
    parts["labeller"] = lambda: predictor.segment(rgb)
    parts["segmenter training step"] = segmenter_step(seg_config, seg_params)
    found = {}

    def frame(p, name):
        def run():
            detections, stages = p.predict_with_times(rgb, depth, K)
            found[name] = sum(d.lost is None for d in detections)
            return stages

        return run

    parts["frame, own masks, verified"] = frame(predictor, "frame, own masks, verified")
    parts["frame, own masks, single pose"] = frame(single, "frame, own masks, single pose")
    ids = sorted(masks)
    absent = sorted(set(predictor.object_ids) - set(ids))
    eight = {**masks, **{o: masks[ids[i]] for i, o in enumerate(absent)}}
    for p, name in ((predictor, "8 objects, verified"), (single, "8 objects, single pose")):
        parts[f"{name} (poses only)"] = lambda p=p: p.predict_with_times(rgb, depth, K, masks=eight)

    rounds = {name: [] for name in parts}
    for _ in range(args.rounds):
        for name, fn in parts.items():
            rounds[name].append(median_ms(fn, args.repeats))
    medians = {name: statistics.median(r) for name, r in rounds.items()}
    for name in ("8 objects, verified", "8 objects, single pose"):
        medians[f"{name} with the labeller"] = medians[f"{name} (poses only)"] + medians["labeller"]
    results = {
        "medians_ms": medians,
        "rounds_ms": rounds,
        "poses_found": found,
        "frame_objects": len(masks),
        "backbone_ratio_pytorch_over_ours": (
            medians["backbone, PyTorch"] / medians["backbone, ours"] if theirs is not None else None
        ),
        "backbone_max_abs_difference": difference,
    }
    for name, value in medians.items():
        print(f"{name}: {value:.1f} ms", flush=True)
    common.save("frame_speed", {"frame": list(rgb.shape[:2]), "rounds": args.rounds, "results": results})


if __name__ == "__main__":
    main()
