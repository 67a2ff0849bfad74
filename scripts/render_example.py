"""Renders one synthetic frame of the built-in catalogue and saves small previews
(colour, depth, masks) under docs/, for looking at what the generator makes.

    python scripts/render_example.py [--seed 0] [--out docs]
"""

import argparse
import pathlib

import cv2
import numpy as np

from ctxpose_jax.synth import catalogue, scenes


def depth_preview(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    d = depth_mm.astype(np.float32)
    lo, hi = np.percentile(d[valid], [1, 99])
    scaled = np.clip((d - lo) / max(hi - lo, 1.0), 0, 1)
    image = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    image[~valid] = 0  # no measurement: black
    return image


def mask_preview(rgb: np.ndarray, masks_visib, masks_full) -> np.ndarray:
    out = (0.35 * rgb[..., ::-1]).astype(np.uint8)
    rng = np.random.default_rng(1)
    for visib, full in zip(masks_visib, masks_full, strict=True):
        colour = rng.integers(80, 256, 3)
        out[visib] = colour
        edge = cv2.morphologyEx(full.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edge] = 255  # amodal outline
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="docs")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    scene = scenes.sample_scene(catalogue.builtin_catalogue(), rng, min_objects=6, max_objects=6)
    camera = scenes.sample_camera(scene, rng, distance=(0.6, 0.8), elevation_deg=(20, 30))
    frame = scenes.render_frame(scene, camera, rng)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    half = lambda im: cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out / "synth_rgb.png"), half(frame.rgb[..., ::-1]))
    cv2.imwrite(str(out / "synth_depth.png"), half(depth_preview(frame.depth)))
    cv2.imwrite(str(out / "synth_masks.png"), half(mask_preview(frame.rgb, frame.masks_visib, frame.masks_full)))
    info = scenes.gt_info(frame)
    print("visible fractions:", [round(i["visib_fract"], 2) for i in info])


if __name__ == "__main__":
    main()
