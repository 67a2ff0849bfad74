"""A view of a scene: a random camera on the upper hemisphere (:func:`sample_camera`), its
RGB-D frame rendered with lighting, shadows and a depth-sensor model (:func:`render_frame`), and
the frame's BOP annotation (:func:`bop_bbox`, :func:`gt_info`).

Poses map model to camera (``x_cam = R x_model + t``, metres); world z up, table at z = 0;
OpenCV pinhole camera. Everything is deterministic given the rng passed in.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from ctxpose_jax.lib3d import render
from ctxpose_jax.synth import appearance as appearance_lib
from ctxpose_jax.synth.scenes import CAMERA_DISTANCE, CAMERA_ELEVATION, LINEMOD_K, Scene, check_camera_range

__all__ = ["RenderedFrame", "look_at", "sample_camera", "table_albedo", "render_frame", "bop_bbox", "gt_info"]


class RenderedFrame(NamedTuple):
    """One rendered view of a scene with its ground truth (:func:`render_frame`)."""

    rgb: np.ndarray  #: (H, W, 3) uint8
    depth: np.ndarray  #: (H, W) uint16 millimetres, 0 = no measurement
    clean_depth: np.ndarray  #: (H, W) float metres before the sensor model
    gt: list[dict]  #: per annotated object: obj_id, R, t (metres, model to camera)
    masks_visib: list[np.ndarray]  #: (H, W) bool per annotated object
    masks_full: list[np.ndarray]  #: (H, W) bool per annotated object (amodal)
    #: per annotated object, pixels of its whole silhouette, the part outside the image included
    px_count_all: list[int]
    #: per annotated object, BOP ``[x, y, w, h]`` of its whole silhouette (may leave the image)
    bbox_obj: list[list[int]]


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0):
    """World-to-camera ``(R, t)`` of an OpenCV camera at ``eye`` looking at ``target``
    (world z up; image y points down)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
    return R, -R @ eye


def sample_camera(
    scene: Scene, rng: np.random.Generator, distance=CAMERA_DISTANCE, elevation_deg=CAMERA_ELEVATION
) -> tuple[np.ndarray, np.ndarray]:
    """A random viewpoint on the upper hemisphere around the scene: world-to-camera
    ``(R, t)`` of a camera ``distance`` metres from the scene's centre at
    ``elevation_deg`` degrees above the table (each uniform in its ``(min, max)``),
    any azimuth, looking at the centre (jittered by 3 cm) with a small roll."""
    check_camera_range(distance, elevation_deg)
    d = rng.uniform(*distance)
    elev = np.radians(rng.uniform(*elevation_deg))
    azim = rng.uniform(0, 2 * np.pi)
    eye = scene.centre + d * np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    target = scene.centre + rng.normal(0, 0.03, 3)
    return look_at(eye, target, roll=rng.normal(0, np.radians(8)))


def table_albedo(points_world: np.ndarray, hues: np.ndarray) -> np.ndarray:
    """The plain appearance's table colour at ``(..., 3)`` world points: wood grain on a
    checkerboard of 15 cm tiles in the scene's two ``hues``."""
    x, y = points_world[..., 0].astype(np.float32), points_world[..., 1].astype(np.float32)
    grain = 0.5 + 0.5 * np.sin(40 * x + 3 * np.sin(7 * y)) * np.sin(9 * y)
    tiles = ((np.floor(x / 0.15) + np.floor(y / 0.15)) % 2)[..., None]
    a = _hue_rgb(hues[0], 0.35, 0.75).astype(np.float32)
    b = _hue_rgb(hues[1], 0.25, 0.55).astype(np.float32)
    return (tiles * a + (1 - tiles) * b) * (0.75 + 0.25 * grain)[..., None]


def _hue_rgb(h, s, v):
    hsv = np.uint8([[[h * 179, s * 255, v * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _background(seed: int, height: int, width: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low = rng.uniform(0.1, 0.9, (6, 8, 3)).astype(np.float32)
    smooth = cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.uniform(0, 1, (60, 80, 3)).astype(np.float32), (width, height))
    return np.clip(0.8 * smooth + 0.2 * fine, 0, 1)


def render_frame(
    scene: Scene,
    camera: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
    K: np.ndarray = LINEMOD_K,
    width: int = 640,
    height: int = 480,
    noise: bool = True,
    intersectors: dict | None = None,
    shadows: bool = False,
) -> RenderedFrame:
    """Renders one RGB-D frame of ``scene`` seen by the world-to-camera pose ``camera``.

    ``intersectors`` caches the per-object :class:`~ctxpose_jax.lib3d.render.RayTracer`
    used for the amodal masks (keyed by object id) between frames. ``shadows``: the
    light casts shadows (:func:`_cast_shadows`); without, no shadow ray is cast and the
    frame's random draws are unchanged.
    """
    R_wc, t_wc = camera
    placements = scene.objects + scene.clutter
    poses = [(R_wc @ p.R, R_wc @ p.t + t_wc) for p in placements]
    rendered = scene.world.render(R_wc, t_wc, K, width, height)
    table_index = len(placements) - 1 - len(scene.room)
    on_table = rendered.instance == table_index
    hit = rendered.instance >= 0
    albedo = rendered.colour.copy()
    world = (rendered.point - t_wc) @ R_wc
    if scene.table is None:
        albedo[on_table] = table_albedo(world[on_table], scene.table_hues)
        light = np.array([rng.normal(0, 0.5), rng.normal(-0.5, 0.4), -1.0], np.float32)
        intensity, ambient = np.float32(rng.uniform(0.5, 1.0)), np.float32(rng.uniform(0.15, 0.45))
        lit = _cast_shadows(scene, rendered, camera, light, rng) if shadows else None
        shaded = render.shade(rendered, albedo, light, intensity=intensity, ambient=ambient, lit=lit)
        background = _background(scene.background_seed, height, width)
    else:
        albedo[on_table] = appearance_lib.look_up(scene.table, world[on_table][:, :2])
        if scene.room:
            edge = on_table.copy()  # the table's sides and legs: world normals away from up
            edge[on_table] = np.abs(rendered.normal[on_table] @ R_wc[:, 2]) < 0.5
            albedo[edge] = appearance_lib.look_up(scene.table_edge, world[edge][:, 1:])
            for k, surface in enumerate(scene.room):
                on = rendered.instance == table_index + 1 + k
                albedo[on] = appearance_lib.look_up(surface.texture, world[on] @ surface.axes.T)
        first_distractor = len(scene.objects)
        for k, texture in enumerate(scene.distractor_textures):
            p = placements[first_distractor + k]
            on = rendered.instance == first_distractor + k
            if np.any(on):
                albedo[on] = appearance_lib.look_up_wrapped(texture, (world[on] - p.t) @ p.R)
        style = appearance_lib.sample_light(rng)
        lit = _cast_shadows(scene, rendered, camera, style.direction, rng) if shadows else None
        shaded = appearance_lib.shade(rendered, albedo, style, lit)
        background = appearance_lib.background_picture(
            np.random.default_rng(scene.background_seed), max(width, height), scene.photographs, scene.saturation
        )
        background = background[:height, :width]
    rgb = np.where(hit[..., None], shaded, background)
    if noise and scene.table is not None:
        rgb8 = appearance_lib.camera_effects(rgb, rng)
    else:
        if noise:
            gain = (rng.uniform(0.85, 1.15, 3) * rng.uniform(0.8, 1.2)).astype(np.float32)
            rgb = rgb * gain + np.float32(rng.uniform(-0.05, 0.05))
            rgb = rgb + rng.uniform(0.005, 0.02) * rng.standard_normal(rgb.shape, dtype=np.float32)
        rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    if noise:
        depth = render.sensor_depth(rendered, rng)
    else:
        depth = np.clip(np.round(rendered.depth * 1000.0), 0, 65535).astype(np.uint16)

    gt, visib, full, px_all, bbox_obj = [], [], [], [], []
    intersectors = {} if intersectors is None else intersectors
    # The amodal masks are traced on a canvas three times the image size (the image
    # in its middle), as BOP's calc_gt_info.py renders them: an object cut by the
    # image border then keeps its whole silhouette in px_count_all and bbox_obj.
    K_canvas = np.array(K, np.float64)
    K_canvas[0, 2] += width
    K_canvas[1, 2] += height
    inside = (slice(height, 2 * height), slice(width, 2 * width))
    for k, (p, (R, t)) in enumerate(zip(scene.objects, poses[: len(scene.objects)], strict=True)):
        if p.obj_id not in intersectors:
            intersectors[p.obj_id] = render.RayTracer(p.mesh)
        gt.append({"obj_id": p.obj_id, "R": R, "t": t})
        visib.append(rendered.instance == k)
        canvas = render.full_mask(intersectors[p.obj_id], R, t, p.mesh, K_canvas, 3 * width, 3 * height)
        canvas[inside] |= visib[-1]
        full.append(canvas[inside].copy())
        px_all.append(int(canvas.sum()))
        bbox_obj.append(bop_bbox(canvas, offset=(width, height)))
    return RenderedFrame(rgb8, depth, rendered.depth, gt, visib, full, px_all, bbox_obj)


def _cast_shadows(scene: Scene, rendered: render.SceneRender, camera, light: np.ndarray, rng) -> np.ndarray:
    """``(H, W)`` float32 fraction of the direct light reaching each pixel's surface:
    the shadows of a directional light (one shadow ray per pixel, Embree), darkened by
    a random 50-95 % (the rest stands for the light an extended lamp and the room still
    send) and blurred by a random 0.5-2.5 pixels (penumbrae)."""
    R_wc, t_wc = camera
    visible = render.light_visibility(scene.world, rendered, R_wc, t_wc, light)
    strength, blur = rng.uniform(0.5, 0.95), rng.uniform(0.5, 2.5)
    lit = np.where(visible, np.float32(1.0), np.float32(1.0 - strength))
    return cv2.GaussianBlur(lit, (0, 0), blur)


def bop_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """BOP ``[x, y, width, height]`` of a mask (``misc.calc_2d_bbox``: the width is
    ``x_max - x_min``), minus ``offset`` ``(x, y)``; ``[-1, -1, -1, -1]`` when empty."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0] - offset[0]), int(rows[0] - offset[1]), int(cols[-1] - cols[0]), int(rows[-1] - rows[0])]


def gt_info(frame: RenderedFrame) -> list[dict]:
    """``scene_gt_info.json`` entries of a frame, as the BOP toolkit's
    ``calc_gt_info.py`` computes them (boxes only for objects with visible pixels)."""
    valid = frame.depth > 0
    info = []
    for visib, full, all_px, bbox_obj in zip(
        frame.masks_visib, frame.masks_full, frame.px_count_all, frame.bbox_obj, strict=True
    ):
        visib_px = int(visib.sum())
        info.append(
            {
                "bbox_obj": bbox_obj if visib_px else [-1, -1, -1, -1],
                "bbox_visib": bop_bbox(visib),
                "px_count_all": all_px,
                "px_count_valid": int((full & valid).sum()),
                "px_count_visib": visib_px,
                "visib_fract": float(visib_px / all_px) if all_px else 0.0,
            }
        )
    return info
