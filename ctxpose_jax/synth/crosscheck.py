"""Scenes of a catalogue drawn by a second, independent renderer: the cross-check.

A model trained on :mod:`ctxpose_jax.synth.scenes`' frames may learn that
generator's quirks (its pixel sampling, shading, sensor model, backgrounds)
instead of the objects. This module draws the same objects (the catalogue's meshes,
vertex colours and resting poses) in scenes whose every other part is written anew:

* **geometry**: the z-buffer rasteriser of :mod:`ctxpose_jax.synth.rasteriser`
  (triangles projected and filled, BOP's pixel-centre convention) instead of ray
  casting;
* **room**: a table and four walls, coloured by value noise in world coordinates
  (the main generator pastes an image-space background);
* **light**: a point light above the table with inverse-square falloff, Phong
  highlights and cast shadows (a shadow map); a coloured ambient term;
* **depth sensor**: structured light as a Kinect v1 measures it: the projector 7.5 cm
  beside the camera leaves no depth where its pattern is occluded (its shadow),
  disparity is noisy and quantised to 1/8 pixel, foreground edges bleed by a pixel,
  grazing surfaces and ranges outside 0.4-3.5 m return nothing;
* **camera**: vignetting, white balance, exposure, gamma, shot and read noise;
* **layout**: objects and distractors (capsules, boxes, cylinders, spheres, 3 to 12
  cm, vertex-coloured patterns) spread on the table by their own sampler, viewed
  from 0.45-1.3 m at 15-65 degrees of elevation.

The frames are written as a BOP split with :func:`ctxpose_jax.synth.writer.write_frame`
(same layout and ``scene_gt_info`` as the main generator), so ``evaluate.py`` reads
them like any dataset (the command: :mod:`ctxpose_jax.cli.crosscheck`).

Scene ``s`` is drawn from ``numpy.random.default_rng([seed, s])``, its frame ``f``
from ``default_rng([seed, s, f])``; lengths are metres, poses map model to camera.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import trimesh

from ctxpose_jax.synth import catalogue as catalogue_lib
from ctxpose_jax.synth import rasteriser, scenes, views, writer

__all__ = ["CrossScene", "sample_cross_scene", "shadow_map", "render_cross_frame", "generate_crosscheck"]

#: Kinect v1: projector-camera baseline (m) and disparity step (pixels)
_BASELINE = 0.075
_DISPARITY_STEP = 1.0 / 8.0
_PROJECTOR_MARGIN = 40
_ROOM_HALF = 1.5  #: the room spans +-1.5 m around the table's centre
_ROOM_HEIGHT = 2.5


class CrossScene(NamedTuple):
    vertices: np.ndarray  #: (V, 3) world frame (z up, table at z = 0)
    normals: np.ndarray  #: (V, 3) unit vertex normals
    colours: np.ndarray  #: (V, 3) linear albedo in [0, 1] (the room's is procedural)
    faces: np.ndarray  #: (F, 3)
    part_of_face: np.ndarray  #: (F,) index into ``parts``
    parts: list  #: per part: ``(obj_id, R, t)`` model to world; obj_id 0 distractor, -1 table, -2 wall
    meshes: list  #: per annotated part (obj_id > 0): its model-frame mesh (for amodal masks)
    centre: np.ndarray  #: (3,) where cameras look
    room_colours: np.ndarray  #: (2, 3) linear albedo of the table and of the walls
    noise_seed: int  #: of the room's value noise
    light: np.ndarray  #: (3,) point light position
    light_colour: np.ndarray  #: (3,) times the intensity
    ambient: np.ndarray  #: (3,) ambient colour times intensity


def _grid_plane(size_u: float, size_v: float, cell: float):
    """Vertices ``(u, v)`` and triangles of a ``size_u x size_v`` grid of ``cell`` squares."""
    nu, nv = int(np.ceil(size_u / cell)) + 1, int(np.ceil(size_v / cell)) + 1
    u, v = np.meshgrid(np.linspace(0, size_u, nu), np.linspace(0, size_v, nv), indexing="ij")
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return np.stack([u.ravel(), v.ravel()], 1), np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _room():
    """Table (z = 0) and four walls, as ``(vertices, normals, faces, obj_id)`` parts.

    Fine grids (5 cm on the table, 20 cm on the walls): the rasteriser drops
    triangles that reach behind the camera instead of clipping them."""
    s, h = _ROOM_HALF, _ROOM_HEIGHT
    uv, faces = _grid_plane(2 * s, 2 * s, 0.05)
    parts = [(np.c_[uv - s, np.zeros(len(uv))], np.tile([0.0, 0.0, 1.0], (len(uv), 1)), faces, -1)]
    uv, faces = _grid_plane(2 * s, h, 0.2)
    along, up = uv[:, 0] - s, uv[:, 1]
    for axis in range(2):
        for sign in (-1.0, 1.0):
            v = np.zeros((len(uv), 3))
            v[:, axis], v[:, 1 - axis], v[:, 2] = sign * s, along, up
            n = np.zeros(3)
            n[axis] = -sign
            parts.append((v, np.tile(n, (len(uv), 1)), faces, -2))
    return parts


def _distractor(rng) -> trimesh.Trimesh:
    size = rng.uniform(0.03, 0.12)
    kind = rng.integers(0, 4)
    if kind == 0:
        mesh = trimesh.creation.capsule(height=size * rng.uniform(0.3, 1.2), radius=size * 0.3, count=[16, 16])
    elif kind == 1:
        mesh = trimesh.creation.box(size * rng.uniform(0.3, 1.0, 3))
        mesh = mesh.subdivide().subdivide()
    elif kind == 2:
        mesh = trimesh.creation.cylinder(radius=size * rng.uniform(0.2, 0.5), height=size, sections=24)
    else:
        mesh = trimesh.creation.uv_sphere(radius=size * 0.5, count=[16, 16])
    base = rng.uniform(0.05, 0.9, 3)
    other = rng.uniform(0.05, 0.9, 3)
    frequency = rng.uniform(20, 80)
    pattern = 0.5 + 0.5 * np.sin(frequency * mesh.vertices @ rng.normal(size=3))
    mesh.visual.vertex_colors = np.c_[
        np.round(255 * (pattern[:, None] * base + (1 - pattern[:, None]) * other)), np.full(len(mesh.vertices), 255)
    ].astype(np.uint8)
    return mesh


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sample_cross_scene(
    catalogue: list[catalogue_lib.CatalogueObject],
    rng: np.random.Generator,
    objects: tuple[int, int] = (3, 6),
    distractors: tuple[int, int] = (4, 10),
) -> CrossScene:
    """Chooses objects (in their resting poses, random yaw) and distractors and
    spreads them on the table without overlapping footprints; draws the room's
    colours and the light."""
    n = int(rng.integers(min(objects[0], len(catalogue)), min(objects[1], len(catalogue)) + 1))
    items = []
    for i in rng.choice(len(catalogue), n, replace=False):
        o = catalogue[i]
        rest = o.rest_poses[rng.choice(len(o.rest_poses), p=o.rest_probabilities)][:3, :3]
        items.append((o.mesh, rest, o.obj_id))
    for _ in range(int(rng.integers(distractors[0], distractors[1] + 1))):
        items.append((_distractor(rng), np.eye(3), 0))
    spread, placed, taken = 0.12, [], []
    for mesh, rest, obj_id in items:
        R = _rotation_z(rng.uniform(0, 2 * np.pi)) @ rest
        v = mesh.vertices @ R.T
        footprint = v[:, :2] - v[:, :2].mean(0)
        radius = float(np.linalg.norm(footprint, axis=1).max())
        while True:
            xy = rng.uniform(-spread, spread, 2)
            if all(np.linalg.norm(xy - q) > radius + r + 0.005 for q, r in taken):
                break
            spread *= 1.02
        taken.append((xy, radius))
        t = np.array([*(xy - v[:, :2].mean(0)), -v[:, 2].min()])
        placed.append((mesh, R, t, obj_id))
    vertices, normals, colours, faces, part_of_face, parts, meshes = [], [], [], [], [], [], []
    offset = 0
    for k, (mesh, R, t, obj_id) in enumerate(placed):
        vertices.append(mesh.vertices @ R.T + t)
        normals.append(mesh.vertex_normals @ R.T)
        colours.append((mesh.visual.vertex_colors[:, :3] / 255.0) ** 2.2)
        faces.append(mesh.faces + offset)
        part_of_face.append(np.full(len(mesh.faces), k))
        parts.append((obj_id, R, t))
        if obj_id > 0:
            meshes.append(mesh)
        offset += len(mesh.vertices)
    for v, n_, f, obj_id in _room():
        vertices.append(v)
        normals.append(n_)
        colours.append(np.zeros((len(v), 3)))
        faces.append(f + offset)
        part_of_face.append(np.full(len(f), len(parts)))
        parts.append((obj_id, np.eye(3), np.zeros(3)))
        offset += len(v)
    centre = np.array([*np.mean([q for q, _ in taken], axis=0), 0.03])
    light = centre + np.array([*rng.uniform(-1.0, 1.0, 2), rng.uniform(0.8, 1.8)])
    tint = rng.uniform(0.8, 1.0, 3)
    return CrossScene(
        np.concatenate(vertices),
        np.concatenate(normals),
        np.concatenate(colours),
        np.concatenate(faces),
        np.concatenate(part_of_face),
        parts,
        meshes,
        centre,
        rng.uniform(0.05, 0.7, (2, 3)),
        int(rng.integers(1 << 31)),
        light,
        tint / tint.max() * rng.uniform(1.5, 3.5),
        rng.uniform(0.05, 0.3) * rng.uniform(0.7, 1.0, 3),
    )


def _value_noise(points: np.ndarray, seed: int, cell: float) -> np.ndarray:
    """Smooth noise in [0, 1] at 2-D ``points`` (N, 2): a random lattice of spacing
    ``cell``, interpolated with a smoothstep, two octaves."""
    rng = np.random.default_rng(seed)
    out = np.zeros(len(points))
    for octave, weight in ((1.0, 0.65), (0.25, 0.35)):
        lattice = rng.uniform(0, 1, (257, 257))
        q = points / (cell * octave) + 128.0
        i = np.clip(np.floor(q).astype(np.int64), 0, 255)
        f = q - i
        f = f * f * (3 - 2 * f)
        a, b = lattice[i[:, 0], i[:, 1]], lattice[i[:, 0] + 1, i[:, 1]]
        c, d = lattice[i[:, 0], i[:, 1] + 1], lattice[i[:, 0] + 1, i[:, 1] + 1]
        low, high = a * (1 - f[:, 0]) + b * f[:, 0], c * (1 - f[:, 0]) + d * f[:, 0]
        out += weight * (low * (1 - f[:, 1]) + high * f[:, 1])
    return out


def _to_camera(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return points @ R.T + t


def _sample_view(scene: CrossScene, rng: np.random.Generator):
    distance = rng.uniform(0.45, 1.3)
    elevation, azimuth = np.radians(rng.uniform(15, 65)), rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    target = scene.centre + rng.uniform(-0.04, 0.04, 3)
    return views.look_at(scene.centre + distance * direction, target, roll=rng.uniform(-0.2, 0.2))


_SHADOW_K = np.array([[400.0, 0, 512], [0, 400.0, 512], [0, 0, 1]])


def shadow_map(scene: CrossScene) -> np.ndarray:
    """Depth seen from the light towards the scene's centre, 1024 x 1024 pixels
    (the same for every frame of a scene)."""
    R, t = views.look_at(scene.light, scene.centre)
    return rasteriser.rasterise(_to_camera(scene.vertices, R, t), scene.faces, _SHADOW_K, 1024, 1024).depth


def _lit(scene: CrossScene, shadow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Whether world ``points`` (N, 3) see the light (points outside the shadow map count as lit)."""
    R, t = views.look_at(scene.light, scene.centre)
    K = _SHADOW_K
    p = _to_camera(points, R, t)
    with np.errstate(divide="ignore", invalid="ignore"):
        col = np.floor(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(np.int64)
        row = np.floor(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(np.int64)
    inside = (p[:, 2] > 0.05) & (col >= 0) & (col < 1024) & (row >= 0) & (row < 1024)
    lit = np.ones(len(points), bool)
    occluder = shadow[row[inside], col[inside]]
    lit[inside] = (occluder == 0) | (p[inside, 2] <= occluder + 0.004 + 0.004 * p[inside, 2])
    return lit


def _structured_light_depth(scene, R, t, K, raster, normal, view, rng) -> np.ndarray:
    """uint16 mm depth as a Kinect v1 measures the clean ``raster`` (module docstring)."""
    height, width = raster.depth.shape
    z = raster.depth
    valid = z > 0
    # The projector sits _BASELINE along the camera's x axis, its pattern a little wider
    # than the camera's view (_PROJECTOR_MARGIN pixels each side): points it cannot see
    # get no pattern.
    K_projector = K.copy()
    K_projector[0, 2] += _PROJECTOR_MARGIN
    projector = rasteriser.rasterise(
        _to_camera(scene.vertices, R, t) - [_BASELINE, 0, 0],
        scene.faces,
        K_projector,
        width + 2 * _PROJECTOR_MARGIN,
        height,
    ).depth
    rows, cols = np.nonzero(valid)
    zc = z[rows, cols]
    xc = (cols + 0.5 - K[0, 2]) * zc / K[0, 0]
    pc = np.floor(K[0, 0] * (xc - _BASELINE) / zc + K_projector[0, 2]).astype(np.int64)
    seen = (pc >= 0) & (pc < width + 2 * _PROJECTOR_MARGIN)
    seen[seen] = zc[seen] <= projector[rows[seen], pc[seen]] + 0.003 + 0.01 * zc[seen]
    keep = np.zeros_like(valid)
    keep[rows[seen], cols[seen]] = True
    grazing = np.abs(np.sum(normal * view, -1)) < np.cos(np.radians(78))
    keep &= ~grazing & (z > 0.4) & (z < 3.5)
    disparity = K[0, 0] * _BASELINE / np.where(keep, z, 1.0)
    disparity += rng.normal(0, 0.05, disparity.shape)
    disparity = np.maximum(np.round(disparity / _DISPARITY_STEP) * _DISPARITY_STEP, _DISPARITY_STEP)
    measured = np.where(keep, K[0, 0] * _BASELINE / disparity, 0.0)
    # Foreground bleeds into the background by a pixel along depth edges, at random.
    nearer = measured.copy()
    for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        neighbour = np.roll(measured, shift, axis=(0, 1))
        jump = (neighbour > 0) & ((measured == 0) | (measured - neighbour > 0.02))
        take = jump & (rng.random(measured.shape) < 0.35)
        nearer = np.where(take, np.where(nearer > 0, np.minimum(nearer, neighbour), neighbour), nearer)
    return np.clip(np.round(nearer * 1000.0), 0, 65535).astype(np.uint16)


def render_cross_frame(
    scene: CrossScene,
    camera: tuple[np.ndarray, np.ndarray],
    rng: np.random.Generator,
    K: np.ndarray = scenes.LINEMOD_K,
    width: int = 640,
    height: int = 480,
    shadow: np.ndarray | None = None,
) -> views.RenderedFrame:
    """One RGB-D frame of ``scene`` from the world-to-camera pose ``camera``, with
    visible and amodal masks of its annotated objects (the main generator's
    :class:`~ctxpose_jax.synth.views.RenderedFrame`; the amodal masks on a canvas three
    times the image, as BOP's ``calc_gt_info.py``). ``shadow``: the scene's
    :func:`shadow_map`, computed when not given."""
    R, t = camera
    K = np.asarray(K, np.float64)
    raster = rasteriser.rasterise(_to_camera(scene.vertices, R, t), scene.faces, K, width, height)
    hit = raster.face >= 0
    face = np.where(hit, raster.face, 0)
    corners = scene.faces[face]
    b = raster.barycentric[..., None]
    point = np.sum(b * scene.vertices[corners], axis=2)
    normal = np.sum(b * scene.normals[corners], axis=2)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    albedo = np.sum(b * scene.colours[corners], axis=2)
    part = np.where(hit, scene.part_of_face[face], -1)
    kinds = np.array([p[0] for p in scene.parts])
    kind = np.where(hit, kinds[np.maximum(part, 0)], 0)
    for room, cell, base in ((-1, 0.08, scene.room_colours[0]), (-2, 0.3, scene.room_colours[1])):
        on = hit & (kind == room)
        if np.any(on):
            p = point[on]
            flat = p[:, :2] if room == -1 else np.c_[p[:, 0] + p[:, 1], p[:, 2]]
            albedo[on] = base * (0.55 + 0.6 * _value_noise(flat, scene.noise_seed + room, cell))[:, None]
    eye = -R.T @ t
    view = eye - point
    view /= np.maximum(np.linalg.norm(view, axis=-1, keepdims=True), 1e-12)
    normal = np.where((np.sum(normal * view, -1) < 0)[..., None], -normal, normal)
    to_light = scene.light - point
    distance2 = np.sum(to_light**2, -1)
    to_light /= np.sqrt(np.maximum(distance2, 1e-12))[..., None]
    lit = np.zeros((height, width), bool)
    lit[hit] = _lit(scene, shadow_map(scene) if shadow is None else shadow, point[hit])
    lambert = np.clip(np.sum(normal * to_light, -1), 0, None) * lit / np.maximum(distance2, 0.25)
    reflected = 2 * np.sum(normal * to_light, -1)[..., None] * normal - to_light
    shininess = rng.uniform(8, 40)
    phong = rng.uniform(0.05, 0.3) * np.clip(np.sum(reflected * view, -1), 0, None) ** shininess * lit
    light = scene.light_colour
    radiance = albedo * (scene.ambient + lambert[..., None] * light) + phong[..., None] * light
    radiance = np.where(hit[..., None], radiance, 0.0)
    cols, rows = np.meshgrid((np.arange(width) - width / 2) / width, (np.arange(height) - height / 2) / width)
    vignette = 1 - rng.uniform(0.1, 0.4) * (cols**2 + rows**2) * 2
    exposure = rng.uniform(0.7, 1.4) * rng.uniform(0.85, 1.15, 3)
    linear = np.clip(radiance * exposure * vignette[..., None], 0, 1)
    linear = linear + np.sqrt(linear) * rng.normal(0, 0.015, linear.shape) + rng.normal(0, 0.004, linear.shape)
    rgb = np.clip(np.round(255 * np.clip(linear, 0, 1) ** (1 / 2.2)), 0, 255).astype(np.uint8)
    depth = _structured_light_depth(scene, R, t, K, raster, normal, view, rng)

    K_canvas = K.copy()
    K_canvas[0, 2] += width
    K_canvas[1, 2] += height
    gt, visib, full, px_all, bbox_obj = [], [], [], [], []
    annotated = [k for k, p in enumerate(scene.parts) if p[0] > 0]
    for k, mesh in zip(annotated, scene.meshes, strict=True):
        obj_id, R_m, t_m = scene.parts[k]
        R_mc, t_mc = R @ R_m, R @ t_m + t
        gt.append({"obj_id": int(obj_id), "R": R_mc, "t": t_mc})
        visib.append(part == k)
        canvas = rasteriser.rasterise(mesh.vertices @ R_mc.T + t_mc, mesh.faces, K_canvas, 3 * width, 3 * height)
        canvas = canvas.face >= 0
        canvas[height : 2 * height, width : 2 * width] |= visib[-1]
        full.append(canvas[height : 2 * height, width : 2 * width].copy())
        px_all.append(int(canvas.sum()))
        bbox_obj.append(views.bop_bbox(canvas, offset=(width, height)))
    return views.RenderedFrame(rgb, depth, raster.depth, gt, visib, full, px_all, bbox_obj)


def _cross_scene(catalogue, rng: np.random.Generator, config: writer.GenerationConfig):
    scene = sample_cross_scene(catalogue, rng)
    return scene, shadow_map(scene)  # the light's shadow map, shared by the scene's frames


def _cross_frame(scene_and_shadow, rng: np.random.Generator, config: writer.GenerationConfig, cache: dict):
    scene, shadow = scene_and_shadow
    camera = _sample_view(scene, rng)
    return render_cross_frame(scene, camera, rng, shadow=shadow), camera


def _cross_settings(config: writer.GenerationConfig) -> dict:
    return {"renderer": "crosscheck", "objects": str(config.objects), "seed": config.seed,
            "frames_per_scene": config.frames_per_scene}  # fmt: skip


#: the second renderer, for :func:`ctxpose_jax.synth.writer.generate`
CROSSCHECK = writer.Renderer(_cross_scene, _cross_frame, _cross_settings, ".crosscheck_settings.json")


def generate_crosscheck(
    out, objects: str = "builtin", num_scenes: int = 8, frames_per_scene: int = 12, seed: int = 0, workers=None
) -> int:
    """Renders the missing frames of a cross-check split ``OUT/test`` (and ``OUT/models``) with
    :func:`ctxpose_jax.synth.writer.generate` and :data:`CROSSCHECK`; returns the number of
    scenes. Reruns keep complete frames; a directory made with other settings is refused."""
    config = writer.GenerationConfig(objects=str(objects), scenes=num_scenes, frames_per_scene=frames_per_scene,
                                     seed=seed, split="test")  # fmt: skip
    writer.generate(out, config, workers=workers, renderer=CROSSCHECK)
    return num_scenes
