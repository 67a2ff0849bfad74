"""Prints the two real-data checks on the LineMOD-Occlusion frame in ../shared:
rendered GT depth against the real depth (median |difference| per object), and the
prepared clouds against the GT-posed models (median distance per object).

    python scripts/real_frame_check.py [--lmo ../shared/data/lmo]
"""

import argparse
import json
import pathlib

import cv2
import numpy as np

from ctxpose_jax.data import bop, input_pipeline
from ctxpose_jax.lib3d import geometry, render
from ctxpose_jax.synth import catalogue


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lmo", default=str(pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"))
    args = parser.parse_args()
    lmo = pathlib.Path(args.lmo)
    scene = lmo / "test" / "000002"
    gt, cam = bop.load_scene_gt(scene)[3], bop.load_scene_camera(scene)[3]
    info = json.loads((scene / "scene_gt_info.json").read_text())["3"]
    objects = {o.obj_id: o for o in catalogue.load_bop_catalogue(lmo / "models")}
    out = render.render_depth(
        [objects[g["obj_id"]].mesh for g in gt], [(g["R"], g["t"]) for g in gt], cam["K"], 640, 480
    )
    real = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(float) * cam["depth_scale"]
    dataset = bop.BopDataset(lmo, "test", render_missing_masks=True)
    print("object  visib_fract  |rendered - real depth| median (mm)  cloud-to-model median (mm)")
    for k, g in enumerate(gt):
        both = (out.instance == k) & (real > 0)
        depth_mm = np.median(np.abs(out.depth[both] * 1000 - real[both]))
        sample = dataset.sample(k, input_pipeline.PipelineConfig(), np.random.default_rng(0))
        if isinstance(sample, input_pipeline.Sample):
            posed = dataset.model_vertices[g["obj_id"]] @ sample.R_gt.T + sample.t_gt
            cloud_mm = 1000 * np.median(np.asarray(geometry.nearest_neighbor_distances(sample.points, posed)))
        else:
            cloud_mm = float("nan")
        print(f"{g['obj_id']:6d}  {info[k]['visib_fract']:11.2f}  {depth_mm:34.1f}  {cloud_mm:26.1f}")


if __name__ == "__main__":
    main()
