"""Generating a synthetic dataset in the BOP format, in parallel and resumably.

Layout (as the BOP toolkit documents it; lengths in mm, depth_scale 1.0)::

    OUT/models/obj_XXXXXX.ply, models_info.json
    OUT/<split>/<scene:06d>/rgb/<im:06d>.png          8-bit RGB
                           depth/<im:06d>.png        uint16 mm, 0 = no measurement
                           mask/<im>_<gt:06d>.png    amodal mask of each annotated object
                           mask_visib/<im>_<gt>.png  visible part
                           scene_gt.json, scene_camera.json, scene_gt_info.json

Scene ``s`` and frame ``f`` are drawn from ``numpy.random.default_rng([seed, s])``
and ``default_rng([seed, s, f])``: the output does not depend on the number of
workers or on interruptions. Each frame's annotations are first written beside
its images (``.frames/<im>.json``, last, atomically); a rerun keeps every
complete frame and renders only the missing ones, then assembles the scene files.

What the scenes and frames look like is the :class:`Renderer`'s: :data:`MAIN` (ray-cast
scenes of :mod:`ctxpose_jax.synth.scenes` and :mod:`ctxpose_jax.synth.views`) by default,
:data:`ctxpose_jax.synth.crosscheck.CROSSCHECK` for the independent second renderer; the
settings check, the models, the worker processes, resuming and the progress are the same
for both.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import pathlib
from collections.abc import Callable
from typing import Any, NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from ctxpose_jax.synth import catalogue as catalogue_lib
from ctxpose_jax.synth import scenes, views
from ctxpose_jax.synth.appearance import PLAIN_DISTRACTORS
from ctxpose_jax.synth.scenes import CAMERA_DISTANCE, CAMERA_ELEVATION, SceneConfig
from ctxpose_jax.utils.files import write_json_atomically

#: Version of the annotations written (scene_gt_info.json), checked against a
#: directory's settings: 2 follows BOP's calc_gt_info.py for objects cut by the
#: image border and BOP's box widths (x_max - x_min).
ANNOTATION_VERSION = 2

__all__ = ["GenerationConfig", "Renderer", "MAIN", "generate", "frame_dir", "write_frame", "assemble_scene"]


class GenerationConfig(NamedTuple):
    objects: str = "builtin"  #: "builtin" or a BOP models directory
    scenes: int = 50  #: number of scenes
    frames_per_scene: int = 20  #: views of each scene
    seed: int = 0  #: base seed of scenes and frames
    split: str = "train"  #: split directory name
    first_scene: int = 0  #: id of the first scene (to add scenes to a split)
    scene: SceneConfig = SceneConfig()  #: what the scenes and their views look like


def frame_dir(out, config: GenerationConfig, scene_id: int) -> pathlib.Path:
    return pathlib.Path(out) / config.split / f"{scene_id:06d}"


class Renderer(NamedTuple):
    """What draws a split's scenes and frames for :func:`generate`. Module-level functions (the
    worker processes are spawned and receive it pickled)."""

    #: ``(catalogue, rng, config)`` -> a scene, drawn once per scene from ``default_rng([seed, s])``
    #: (anything the frames of the scene share, e.g. a shadow map, may come with it)
    sample_scene: Callable[[Any, np.random.Generator, GenerationConfig], Any]
    #: ``(scene, rng, config, cache)`` -> ``(views.RenderedFrame, (R_w2c, t_w2c))`` of one frame, drawn from
    #: ``default_rng([seed, s, f])``; ``cache`` a dict the worker keeps across frames
    render_frame: Callable[[Any, np.random.Generator, GenerationConfig, dict], tuple]
    #: ``config`` -> the settings a directory records (``settings_file``); a rerun with others is refused
    settings: Callable[[GenerationConfig], dict]
    settings_file: str
    #: settings added after directories were written, with the value those had
    added_settings: tuple = ()


def _main_scene(catalogue, rng: np.random.Generator, config: GenerationConfig) -> scenes.Scene:
    return scenes.sample_scene(catalogue, rng, config.scene)


def _main_frame(scene: scenes.Scene, rng: np.random.Generator, config: GenerationConfig, cache: dict):
    camera = views.sample_camera(scene, rng, config.scene.camera_distance, config.scene.camera_elevation)
    frame = views.render_frame(
        scene,
        camera,
        rng,
        width=config.scene.width,
        height=config.scene.height,
        intersectors=cache.setdefault("intersectors", {}),
        shadows=config.scene.shadows,
    )
    return frame, camera


def _main_settings(config: GenerationConfig) -> dict:
    scene = {k: [float(x) for x in v] if isinstance(v, tuple) else v for k, v in config.scene._asdict().items()}
    return {"objects": _objects(config.objects), "seed": config.seed, "annotation_version": ANNOTATION_VERSION,
            **scene}  # fmt: skip


_WORKER: dict = {}


def _init_worker(objects: str) -> None:
    _WORKER["catalogue"] = catalogue_lib.load_catalogue(objects)
    _WORKER["scenes"] = {}
    _WORKER["cache"] = {}


def _scene(renderer: Renderer, config: GenerationConfig, scene_id: int):
    cache = _WORKER["scenes"]
    if scene_id not in cache:
        cache.clear()
        rng = np.random.default_rng([config.seed, scene_id])
        cache[scene_id] = renderer.sample_scene(_WORKER["catalogue"], rng, config)
    return cache[scene_id]


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp.png")
    # Fast compression: PNG level 1 writes 2-3x faster than the default for ~10 % more bytes.
    if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"{path}: cannot write image")
    os.replace(tmp, path)


def _render_task(task) -> tuple[int, int]:
    out, renderer, config, scene_id, im_id = task
    scene = _scene(renderer, config, scene_id)
    rng = np.random.default_rng([config.seed, scene_id, im_id])
    frame, camera = renderer.render_frame(scene, rng, config, _WORKER["cache"])
    write_frame(frame_dir(out, config, scene_id), im_id, frame, camera)
    return scene_id, im_id


def write_frame(
    d: pathlib.Path, im_id: int, frame: views.RenderedFrame, camera, K: np.ndarray = scenes.LINEMOD_K
) -> None:
    """Writes one frame's images and masks into the scene directory ``d`` and its
    annotations (camera ``(R_w2c, t_w2c)`` in metres, GT poses, ``gt_info``) into
    ``d/.frames/<im>.json``, last and atomically: a frame with that file is complete.
    :func:`assemble_scene` gathers those into the scene's BOP files."""
    for sub in ("rgb", "depth", "mask", "mask_visib", ".frames"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    _write_png(d / "rgb" / f"{im_id:06d}.png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    _write_png(d / "depth" / f"{im_id:06d}.png", frame.depth)
    for k, (full, visib) in enumerate(zip(frame.masks_full, frame.masks_visib, strict=True)):
        _write_png(d / "mask" / f"{im_id:06d}_{k:06d}.png", full.astype(np.uint8) * 255)
        _write_png(d / "mask_visib" / f"{im_id:06d}_{k:06d}.png", visib.astype(np.uint8) * 255)
    R_wc, t_wc = camera
    record = {
        "camera": {
            "cam_K": np.asarray(K, np.float64).ravel().tolist(),
            "depth_scale": 1.0,
            "cam_R_w2c": R_wc.ravel().tolist(),
            "cam_t_w2c": (t_wc * 1000.0).tolist(),
        },
        "gt": [
            {"cam_R_m2c": g["R"].ravel().tolist(), "cam_t_m2c": (g["t"] * 1000.0).tolist(), "obj_id": g["obj_id"]}
            for g in frame.gt
        ],
        "gt_info": views.gt_info(frame),
    }
    write_json_atomically(d / ".frames" / f"{im_id:06d}.json", record)


def assemble_scene(d: pathlib.Path, frames: int) -> None:
    """Writes ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json`` of the
    scene directory ``d`` from its frames' records (see :func:`write_frame`)."""
    records = {im: json.loads((d / ".frames" / f"{im:06d}.json").read_text()) for im in range(frames)}
    write_json_atomically(d / "scene_camera.json", {str(im): r["camera"] for im, r in records.items()})
    write_json_atomically(d / "scene_gt.json", {str(im): r["gt"] for im, r in records.items()})
    write_json_atomically(d / "scene_gt_info.json", {str(im): r["gt_info"] for im, r in records.items()})


def _objects(objects) -> str:
    """``"builtin"``, or the models directory as an absolute path with links resolved (the
    same directory however it is named)."""
    return str(objects) if str(objects) == "builtin" else str(pathlib.Path(objects).resolve())


def _check_same_generator(out: pathlib.Path, config: GenerationConfig, renderer: Renderer) -> None:
    """Refuses to mix frames of different generator settings in one directory."""
    path = out / renderer.settings_file
    settings = renderer.settings(config)
    if path.is_file():
        old = {**dict(renderer.added_settings), **json.loads(path.read_text())}
        old["objects"] = _objects(old["objects"])
        changed = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
        if changed:
            raise ValueError(
                f"{out} was generated with other settings {changed} (old, new); "
                "use another output directory (or delete this one to generate it anew)"
            )
    else:
        write_json_atomically(path, settings)


#: the main generator: scenes of synth.scenes, frames ray-cast by synth.views
MAIN = Renderer(
    _main_scene,
    _main_frame,
    _main_settings,
    ".synth_settings.json",
    added_settings=(
        ("appearance", "plain"),
        ("object_coloured_distractors", 0.0),
        ("shadows", False),
        ("photographs", 0.0),
        ("clutter_saturation", 1.0),
        ("upright", 0.0),
        ("compound_distractors", 0.0),
        ("room", 0.0),
        ("camera_distance", list(CAMERA_DISTANCE)),
        ("camera_elevation", list(CAMERA_ELEVATION)),
        ("plain_distractors", PLAIN_DISTRACTORS),
    ),
)


def generate(
    out,
    config: GenerationConfig = GenerationConfig(),
    workers: int | None = None,
    progress: bool = True,
    renderer: Renderer = MAIN,
) -> dict:
    """Renders the missing frames of ``config`` into ``out`` (see the module docstring).

    Args:
      workers: processes (default: one per available core; 1 renders in-process).
      progress: show a progress bar.
      renderer: what draws the scenes and frames (:data:`MAIN`).

    Returns:
      ``{"rendered": frames rendered now, "kept": frames found complete}``.
    """
    scenes.check_scene_config(config.scene)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_same_generator(out, config, renderer)
    models = out / "models"
    if not (models / "models_info.json").is_file():
        objects = catalogue_lib.load_catalogue(config.objects)
        catalogue_lib.write_bop_models(objects, models)
    tasks, kept = [], 0
    scene_ids = range(config.first_scene, config.first_scene + config.scenes)
    for scene_id in scene_ids:
        d = frame_dir(out, config, scene_id)
        for sub in ("rgb", "depth", "mask", "mask_visib", ".frames"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        for im_id in range(config.frames_per_scene):
            if (d / ".frames" / f"{im_id:06d}.json").is_file():
                kept += 1
            else:
                tasks.append((str(out), renderer, config, scene_id, im_id))
    workers = workers or len(os.sched_getaffinity(0))
    bar = tqdm(total=len(tasks), desc="rendering", unit="frame", disable=not progress or not tasks)
    if workers <= 1 or len(tasks) <= 1:
        _init_worker(config.objects)
        for task in tasks:
            _render_task(task)
            bar.update()
    else:
        # Spawned, not forked: the parent may hold JAX's threads.
        ctx = multiprocessing.get_context("spawn")
        chunk = max(1, min(config.frames_per_scene, len(tasks) // (4 * workers) or 1))
        with ctx.Pool(workers, initializer=_init_worker, initargs=(config.objects,)) as pool:
            for _ in pool.imap_unordered(_render_task, tasks, chunksize=chunk):
                bar.update()
    bar.close()
    for scene_id in scene_ids:
        assemble_scene(frame_dir(out, config, scene_id), config.frames_per_scene)
    return {"rendered": len(tasks), "kept": kept}
