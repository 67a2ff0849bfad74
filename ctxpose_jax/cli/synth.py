"""Renders a synthetic RGB-D dataset in the BOP format.

    ctxpose-synth --objects builtin --scenes 50 --frames-per-scene 20 \\
        --out data/synth --seed 0 [--split train] [--workers 2] [scene options]

``--objects`` is ``builtin`` (the built-in catalogue) or a BOP models directory
(PLY in mm with vertex colours and models_info.json), e.g. LineMOD's. Rerunning
the same command keeps the frames already rendered; a directory holds the frames of
one setting of the scene options only (the generator refuses to mix them). The scene
options are the fields of :class:`ctxpose_jax.synth.scenes.SceneConfig`, which a
training configuration sets as ``data.scene.FIELD``.
"""

import argparse

from ctxpose_jax import __version__
from ctxpose_jax.cli import common
from ctxpose_jax.synth.scenes import APPEARANCES, SceneConfig
from ctxpose_jax.synth.writer import GenerationConfig, generate

__all__ = ["main"]


def main(argv=None):
    parser = argparse.ArgumentParser(prog="ctxpose-synth", description=__doc__, formatter_class=common.HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ctxpose-jax {__version__}")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    common.add_field_options(parser, GenerationConfig, skip=("scene",))
    scene_options = parser.add_argument_group("scene options")
    common.add_field_options(scene_options, SceneConfig, choices={"appearance": APPEARANCES})
    args = parser.parse_args(argv)
    config = common.values_of(args, GenerationConfig, scene=common.values_of(args, SceneConfig))
    try:
        result = generate(args.out, config, workers=args.workers)
    except ValueError as err:
        common.fail(parser, err)
    print(f"{result['rendered']} frames rendered, {result['kept']} kept, in {args.out}")


if __name__ == "__main__":
    main()
