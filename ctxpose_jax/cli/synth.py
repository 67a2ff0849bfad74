"""Renders a synthetic RGB-D dataset in the BOP format.

    ctxpose-synth --objects builtin --scenes 50 --frames-per-scene 20 \
        --out data/synth --seed 0 [--split train] [--workers 2]

``--objects`` is ``builtin`` (the built-in catalogue) or a BOP models directory
(PLY in mm with vertex colours and models_info.json), e.g. LineMOD's. Rerunning
the same command keeps the frames already rendered.
"""

import argparse

from ctxpose_jax import __version__
from ctxpose_jax.cli import common
from ctxpose_jax.synth.writer import GenerationConfig, generate


def main(argv=None):
    defaults = GenerationConfig()
    parser = argparse.ArgumentParser(prog="ctxpose-synth", description=__doc__, formatter_class=common.HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")

    def probability(flag: str, text: str) -> None:
        field = flag[2:].replace("-", "_")
        parser.add_argument(flag, type=float, default=getattr(defaults, field), metavar="P", help=text)

    parser.add_argument("--objects", default=defaults.objects, help="'builtin' or a BOP models directory")
    parser.add_argument("--scenes", type=int, default=defaults.scenes, help="number of scenes")
    parser.add_argument("--frames-per-scene", type=int, default=defaults.frames_per_scene, help="views per scene")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="base random seed")
    parser.add_argument("--split", default=defaults.split, help="split directory name (train, test, ...)")
    parser.add_argument("--first-scene", type=int, default=defaults.first_scene, help="id of the first scene")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    parser.add_argument(
        "--min-objects", type=int, default=defaults.min_objects, help="annotated objects per scene, at least"
    )
    parser.add_argument(
        "--max-objects", type=int, default=defaults.max_objects, help="annotated objects per scene, at most"
    )
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument(
        "--appearance",
        default=defaults.appearance,
        choices=["plain", "randomised"],
        help="randomised: domain randomisation",
    )
    probability(
        "--object-coloured-distractors",
        "randomised only: probability that a distractor is painted in the objects' colours",
    )
    parser.add_argument("--shadows", action="store_true", help="the light casts shadows")
    probability(
        "--photographs", "randomised only: probability that a picture is a real photograph (needs the photos extra)"
    )
    parser.add_argument(
        "--clutter-saturation",
        type=float,
        default=defaults.clutter_saturation,
        metavar="S",
        help="randomised only: the largest HSV saturation (0-1) of the table's, distractors' and background's colours",
    )
    probability(
        "--upright",
        "probability that an object stands in its model's upright pose (z axis up) instead of a stable pose",
    )
    probability(
        "--compound-distractors",
        "probability that a distractor is a shape of several parts (a mug, a toy car, ...) instead of one primitive",
    )
    probability("--room", "randomised only: probability that the table is a finite board on a floor inside walls")
    probability(
        "--plain-distractors",
        "randomised only: probability that a distractor wears one plain colour, not a picture",
    )

    def camera_range(flag: str, text: str) -> None:
        field = flag[2:].replace("-", "_")
        parser.add_argument(
            flag, type=float, nargs=2, default=getattr(defaults, field), metavar=("MIN", "MAX"), help=text
        )

    camera_range("--camera-distance", "the cameras' distance from the scene's centre, metres")
    camera_range("--camera-elevation", "the cameras' elevation above the table, degrees (below 90)")
    args = parser.parse_args(argv)
    config = GenerationConfig(**{field: getattr(args, field) for field in GenerationConfig._fields})
    config = config._replace(
        camera_distance=tuple(config.camera_distance), camera_elevation=tuple(config.camera_elevation)
    )
    result = generate(args.out, config, workers=args.workers)
    print(f"{result['rendered']} frames rendered, {result['kept']} kept, in {args.out}")


if __name__ == "__main__":
    main()
