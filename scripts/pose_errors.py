"""Rotation and translation errors of a checkpoint's initial poses, by object type.

    python scripts/pose_errors.py --checkpoint workdir/demo --dataset data/synth [--frames 40]

Runs the estimator (no refinement) with the ground-truth masks on the first frames
of the test split and prints, for symmetric and non-symmetric objects, the median
rotation error (degrees; BOP's ``re``, blind to symmetries) and translation error.
A uniformly random rotation has a median error of 132 degrees.
"""

import argparse

import numpy as np

from ctxpose_jax.data import bop
from ctxpose_jax.evaluation import metrics
from ctxpose_jax.inference.predictor import Predictor


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--dataset", required=True, help="BOP dataset root")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    predictor = Predictor.load(args.checkpoint)
    dataset = bop.BopDataset(args.dataset, args.split, object_ids=predictor.object_ids)
    errors = {True: [], False: []}
    for group in dataset.frame_groups()[: args.frames]:
        frame, instances = dataset.frame_instances(group)
        detections = {
            d.obj_id: d
            for d in predictor.predict(
                frame.rgb, frame.depth, frame.K, iterations=0, masks={i.obj_id: i.mask for i in instances}
            )
        }
        for inst in instances:
            d = detections[inst.obj_id]
            if d.lost is None:
                rotation = float(metrics.rotation_error(np.float32(d.R), np.float32(inst.R)))
                errors[inst.obj_id in dataset.symmetric_ids].append((rotation, float(np.linalg.norm(d.t - inst.t))))
    for symmetric, rows in errors.items():
        rows = np.array(rows).reshape(-1, 2)
        print(
            f"{'symmetric' if symmetric else 'non-symmetric'}: {len(rows)} instances, median rotation error "
            f"{np.median(rows[:, 0]):.1f} deg, median translation error {100 * np.median(rows[:, 1]):.2f} cm"
        )


if __name__ == "__main__":
    main()
