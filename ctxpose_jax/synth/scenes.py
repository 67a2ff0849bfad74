"""Random tabletop scenes and their RGB-D frames.

A scene is a set of catalogue objects and distractor primitives resting on a
textured table (world frame: z up, table at z = 0) without interpenetration
(their footprint circles do not overlap). A frame is one view of it from a
random viewpoint on the upper hemisphere, 0.4 to 1.5 m away (LineMOD's range),
under random lighting, with a depth-sensor model and colour noise. The
``"randomised"`` appearance (:mod:`ctxpose_jax.synth.appearance`) adds more and
larger distractors, pictures on the table, the distractors and the background,
coloured light and a camera model; ``"plain"`` is the original look. Options of
:func:`sample_scene` make distractors of several parts (household shapes) and put
the table, finite, in a room (floor and walls).

Everything is deterministic given the rng passed in.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import trimesh

from ctxpose_jax.lib3d import render
from ctxpose_jax.synth import appearance as appearance_lib
from ctxpose_jax.synth.catalogue import CatalogueObject

__all__ = [
    "APPEARANCES",
    "LINEMOD_K",
    "Placement",
    "RoomSurface",
    "Scene",
    "SceneConfig",
    "check_scene_config",
    "sample_scene",
    "check_camera_range",
    "CAMERA_DISTANCE",
    "CAMERA_ELEVATION",
]

APPEARANCES = ("plain", "randomised")
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


#: the cameras' distance from the scene's centre (metres) and elevation above the table (degrees), at least and at most
CAMERA_DISTANCE = (0.4, 1.5)
CAMERA_ELEVATION = (10.0, 70.0)


class SceneConfig(NamedTuple):
    """What a synthetic scene and its views look like: every option of the generator that
    changes a frame. The training configuration nests it (``data.scene``), the generator
    takes it (:class:`~ctxpose_jax.synth.writer.GenerationConfig`) and ``ctxpose-synth``
    builds its options from its fields (each field's comment is the option's help).

    Every probability draws no random number at 0 (``clutter_saturation`` at 1,
    ``plain_distractors`` at its default), so that setting one option leaves the draws of
    every scene made without it unchanged. Options marked "randomised only" need
    ``appearance="randomised"`` (plain scenes have no textures).

    ``upright`` gives the pose LineMOD's objects stand in (in LM-O's RGB-D frame every
    object's z axis is within 2-19 degrees of the table's normal), which the convex hull's
    stable poses give some objects rarely or never (the driller, the glue). With ``room``
    the table is a board on legs (0.6-1.6 m a side, 2-5 cm thick, its edges painted apart)
    on a floor 0.65-0.8 m below it, inside four walls 1.7-3 m from the scene's centre
    (beyond the cameras' reach), floor and walls hung with pictures
    (:func:`~ctxpose_jax.synth.appearance.room_texture`); else the table is a 3 m board
    before a background picture. The room is drawn after everything else, so a scene with a
    room has the objects, distractors and textures of the same scene without.
    """

    min_objects: int = 3  #: annotated objects per scene, at least
    max_objects: int = 6  #: annotated objects per scene, at most
    width: int = 640  #: image width, pixels
    height: int = 480  #: image height, pixels
    #: "plain" or "randomised" (domain randomisation of what a segmenter must not rely on: pictures on the
    #: background, the table and 6 to 16 larger distractors, tinted light, camera blur, noise and JPEG)
    appearance: str = "plain"
    #: randomised only: probability that a distractor is painted in the colours of one of the objects
    object_coloured_distractors: float = 0.0
    shadows: bool = False  #: the light casts shadows (one shadow ray per pixel)
    #: randomised only: probability that a picture (background, table sheet, distractor paint) is a real
    #: photograph (needs the photos extra)
    photographs: float = 0.0
    #: randomised only: the largest HSV saturation (0-1) of the table's, distractors' and background's drawn
    #: colours (the objects and photographs keep theirs; 1: unscaled)
    clutter_saturation: float = 1.0
    #: probability that an object stands upright (its model's z axis up, turned about it) instead of in a
    #: stable pose of its convex hull
    upright: float = 0.0
    #: probability that a distractor is a shape of several parts (a mug, a bottle, a toy car, ...) instead of
    #: one primitive
    compound_distractors: float = 0.0
    #: randomised only: probability that the table is a finite board on a floor inside four walls
    room: float = 0.0
    #: randomised only: probability that a distractor not painted in the objects' colours wears one plain
    #: colour instead of a picture
    plain_distractors: float = appearance_lib.PLAIN_DISTRACTORS
    #: the cameras' distance from the scene's centre, metres, at least and at most
    camera_distance: tuple = CAMERA_DISTANCE
    #: the cameras' elevation above the table, degrees, at least and at most (below 90)
    camera_elevation: tuple = CAMERA_ELEVATION


def check_scene_config(config: SceneConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` that cannot be used."""
    if not 1 <= config.min_objects <= config.max_objects:
        raise ValueError(
            f"objects per scene: need 1 <= min_objects <= max_objects, got {config.min_objects}, {config.max_objects}"
        )
    if config.width < 1 or config.height < 1:
        raise ValueError(f"image size must be positive, got {config.width} x {config.height}")
    if config.appearance not in APPEARANCES:
        raise ValueError(f"appearance must be one of {APPEARANCES}, got {config.appearance!r}")
    randomised = config.appearance == "randomised"
    defaults = SceneConfig()
    for name in ("object_coloured_distractors", "photographs", "upright", "compound_distractors", "room",
                 "plain_distractors"):  # fmt: skip
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(config, name)}")
    appearance_lib.check_saturation(config.clutter_saturation)
    for name in ("object_coloured_distractors", "photographs", "clutter_saturation", "room", "plain_distractors"):
        if getattr(config, name) != getattr(defaults, name) and not randomised:
            raise ValueError(f"{name} needs the randomised appearance (plain scenes have no textures)")
    check_camera_range(config.camera_distance, config.camera_elevation)


class Placement(NamedTuple):
    mesh: trimesh.Trimesh
    R: np.ndarray  #: model to world
    t: np.ndarray
    obj_id: int  #: catalogue id; 0 for distractors, -1 for the table and the room's floor and walls


class RoomSurface(NamedTuple):
    texture: appearance_lib.SurfaceTexture
    axes: np.ndarray  #: (2, 3) world directions of the texture's u and v on the surface


class Scene(NamedTuple):
    objects: list[Placement]  #: annotated catalogue objects
    clutter: list[Placement]  #: distractors, the table, the room's floor and walls if any (not annotated)
    centre: np.ndarray  #: (3,) world point the cameras look at
    table_hues: np.ndarray  #: (2,) hues of the table's texture
    background_seed: int
    world: render.SceneMesh  #: objects, then clutter, merged in the world frame
    #: randomised appearance only: the table's texture and one per distractor (clutter order)
    table: appearance_lib.SurfaceTexture | None = None
    distractor_textures: tuple = ()
    photographs: float = 0.0  #: randomised only: probability that the background is a photograph
    saturation: float = 1.0  #: randomised only: the largest HSV saturation of the background's colours
    #: randomised only: the floor and the walls around a finite table (clutter after the table)
    room: tuple[RoomSurface, ...] = ()
    #: randomised, with a room only: the paint of the table's edges and legs
    table_edge: appearance_lib.SurfaceTexture | None = None


def _rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _plain_colour(rng) -> np.ndarray:
    """(3,) uint8 RGB of a random hue, saturation and value 80-255 of 255."""
    hue = rng.uniform()
    hsv = np.uint8([[[hue * 179, rng.uniform(80, 255), rng.uniform(80, 255)]]])
    return np.array(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def _distractor(rng, sizes=(0.03, 0.09)) -> trimesh.Trimesh:
    kind = rng.integers(0, 4)
    size = rng.uniform(*sizes)
    if kind == 0:
        mesh = trimesh.creation.box(rng.uniform(0.4, 1.0, 3) * size * 1.5)
    elif kind == 1:
        mesh = trimesh.creation.cylinder(size * 0.4, size * rng.uniform(0.8, 2.0), sections=20)
    elif kind == 2:
        mesh = trimesh.creation.icosphere(2, size * 0.5)
    else:
        mesh = trimesh.creation.cone(size * 0.5, size * 1.2, sections=20)
    mesh.visual.vertex_colors = np.tile(np.append(_plain_colour(rng), 255), (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def _compound_distractor(rng, sizes=(0.03, 0.16)) -> trimesh.Trimesh:
    """A distractor of several parts, shaped like the household clutter of LineMOD's
    scenes rather than one primitive: a mug (cylinder and handle), a bottle (body,
    shoulder, neck), a toy car (body, cabin, wheels), a figurine (stacked spheres with
    ears), a lamp (base, thin rod, head) or a tool (block and slanted grip); one plain
    colour, ``size`` (drawn from ``sizes``, metres) its largest extent, about."""
    kind, s = int(rng.integers(0, 6)), rng.uniform(*sizes)
    creation = trimesh.creation
    up = lambda mesh, z: mesh.apply_translation((0.0, 0.0, z))
    if kind == 0:  # mug
        r, h = s * rng.uniform(0.25, 0.4), s * rng.uniform(0.6, 1.0)
        handle = creation.torus(h * 0.25, r * 0.12, major_sections=24, minor_sections=8)
        handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
        parts = [up(creation.cylinder(r, h, sections=24), h / 2), handle.apply_translation((r, 0.0, h / 2))]
    elif kind == 1:  # bottle
        r, h = s * rng.uniform(0.12, 0.25), s * rng.uniform(0.6, 0.8)
        neck = s - h - r
        parts = [
            up(creation.cylinder(r, h, sections=20), h / 2),
            up(creation.cone(r, r, sections=20), h),
            up(creation.cylinder(r * 0.35, max(neck, r), sections=12), h + r * 0.5 + max(neck, r) / 2),
        ]
    elif kind == 2:  # toy car
        length, width, height = s, s * rng.uniform(0.35, 0.5), s * rng.uniform(0.15, 0.25)
        wheel = height * rng.uniform(0.6, 0.9)
        parts = [up(creation.box((length, width, height)), wheel + height / 2)]
        parts.append(up(creation.box((length * 0.5, width * 0.9, height)), wheel + 1.5 * height))
        for x in (-0.32 * length, 0.32 * length):
            for y in (-width / 2, width / 2):
                tyre = creation.cylinder(wheel, width * 0.15, sections=16)
                tyre.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
                parts.append(tyre.apply_translation((x, y, wheel)))
    elif kind == 3:  # figurine
        body, head = s * rng.uniform(0.25, 0.35), s * rng.uniform(0.15, 0.25)
        parts = [up(creation.icosphere(2, body), body), up(creation.icosphere(2, head), 2 * body + 0.8 * head)]
        for side in (-1, 1):
            ear = creation.icosphere(1, head * 0.35)
            parts.append(ear.apply_translation((0.0, side * head * 0.7, 2 * body + 1.5 * head)))
    elif kind == 4:  # lamp
        base, rod = s * rng.uniform(0.2, 0.3), s * rng.uniform(0.6, 0.9)
        parts = [
            up(creation.cylinder(base, s * 0.05, sections=20), s * 0.025),
            up(creation.cylinder(s * 0.02, rod, sections=8), rod / 2),
            up(creation.cone(s * 0.2, s * 0.2, sections=16), rod),
        ]
    else:  # tool: a block with a slanted grip
        block = creation.box((s, s * rng.uniform(0.25, 0.4), s * rng.uniform(0.25, 0.4)))
        grip_length = s * rng.uniform(0.4, 0.7)
        grip = creation.cylinder(s * 0.1, grip_length, sections=12)
        grip.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(-0.4, 0.4), (0, 1, 0)))
        top = grip_length + block.extents[2] / 2
        parts = [up(grip, grip_length / 2), block.apply_translation((s * 0.3, 0.0, top))]
    mesh = trimesh.util.concatenate(parts)
    mesh.visual.vertex_colors = np.tile(np.append(_plain_colour(rng), 255), (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def _rest_on_table(mesh, rest: np.ndarray, yaw: float, xy: np.ndarray):
    """Model-to-world pose that rests ``mesh`` on z = 0 at ``xy`` after ``rest``."""
    R = _rotation_z(yaw) @ rest[:3, :3]
    v = mesh.vertices @ R.T
    t = np.array([xy[0], xy[1], 0.0]) - np.array([*v[:, :2].mean(0), v[:, 2].min()])
    return R, t


def _footprint(mesh, R):
    v = (mesh.vertices @ R.T)[:, :2]
    return float(np.max(np.linalg.norm(v - v.mean(0), axis=1)))


def sample_scene(
    catalogue: list[CatalogueObject],
    rng: np.random.Generator,
    config: SceneConfig = SceneConfig(),
    distractors: tuple[int, int] | None = None,
) -> Scene:
    """Chooses objects and distractors as ``config`` says (checked first,
    :func:`check_scene_config`) and places them on the table.

    ``distractors``: how many, at least and at most (default: 3 to 8 plain, 6 to 16
    randomised, those also up to 16 cm instead of 9 cm: LineMOD's object sizes).
    Object-coloured distractors wear :func:`~ctxpose_jax.synth.appearance.object_coloured_texture`,
    the others :func:`~ctxpose_jax.synth.appearance.distractor_texture`; compound ones are
    :func:`_compound_distractor`'s shapes.
    """
    check_scene_config(config)
    randomised = config.appearance == "randomised"
    if distractors is None:
        distractors = (6, 16) if randomised else (3, 8)
    sizes = (0.03, 0.16) if randomised else (0.03, 0.09)
    n = int(rng.integers(min(config.min_objects, len(catalogue)), min(config.max_objects, len(catalogue)) + 1))
    chosen = [catalogue[i] for i in rng.choice(len(catalogue), n, replace=False)]
    items = []
    for o in chosen:
        if config.upright > 0 and rng.uniform() < config.upright:
            rest = np.eye(4)
        else:
            rest = o.rest_poses[rng.choice(len(o.rest_poses), p=o.rest_probabilities)]
        items.append((o.mesh, rest, o.obj_id))
    for _ in range(int(rng.integers(distractors[0], distractors[1] + 1))):
        shape = (
            _compound_distractor
            if config.compound_distractors > 0 and rng.uniform() < config.compound_distractors
            else _distractor
        )
        items.append((shape(rng, sizes), np.eye(4), 0))
    placed, circles, radius = [], [], 0.06
    for mesh, rest, obj_id in items:
        yaw = rng.uniform(0, 2 * np.pi)
        R0 = _rotation_z(yaw) @ rest[:3, :3]
        r = _footprint(mesh, R0)
        for _ in range(200):
            xy = rng.uniform(-radius, radius, 2)
            if all(np.linalg.norm(xy - c) > r + rc + 0.002 for c, rc in circles):
                break
            radius *= 1.01  # the table area grows until the object fits
        circles.append((xy, r))
        R, t = _rest_on_table(mesh, rest, yaw, xy)
        placed.append(Placement(mesh, R, t, obj_id))
    distractor_placements = [p for p in placed if p.obj_id == 0]
    objects = [p for p in placed if p.obj_id > 0]
    centre = np.append(np.mean([c for c, _ in circles], axis=0), 0.04)
    table_hues, background_seed = rng.uniform(0, 1, 2), int(rng.integers(1 << 31))
    look = {}
    if randomised:
        textures = tuple(
            _distractor_texture(
                catalogue,
                rng,
                config.object_coloured_distractors,
                config.photographs,
                config.clutter_saturation,
                config.plain_distractors,
            )
            for _ in distractor_placements
        )
        look = dict(
            table=appearance_lib.table_texture(rng, config.photographs, config.clutter_saturation),
            distractor_textures=textures,
            photographs=config.photographs,
            saturation=config.clutter_saturation,
        )
    table = trimesh.creation.box((3.0, 3.0, 0.02)).apply_translation((0, 0, -0.01))
    surfaces = []
    if config.room > 0 and rng.uniform() < config.room:
        table, surfaces = _room(rng, circles, centre, config.photographs, config.clutter_saturation)
        look.update(
            room=tuple(surface for surface, _ in surfaces),
            table_edge=appearance_lib.plain_texture(rng, config.clutter_saturation),
        )
    table.visual.vertex_colors = np.tile([255, 255, 255, 255], (len(table.vertices), 1)).astype(np.uint8)
    clutter = distractor_placements + [Placement(table, np.eye(3), np.zeros(3), -1)]
    clutter += [Placement(mesh, np.eye(3), np.zeros(3), -1) for _, mesh in surfaces]
    everything = objects + clutter
    world = render.SceneMesh(
        [p.mesh for p in everything], [(p.R, p.t) for p in everything], flat=[p.obj_id == -1 for p in everything]
    )
    return Scene(objects, clutter, centre, table_hues, background_seed, world, **look)


def _room(rng, circles, centre, photographs: float, saturation: float):
    """A finite table on legs covering the footprints ``circles`` with 3 cm to spare,
    and the floor and four walls around it: the table's mesh and ``(RoomSurface,
    mesh)`` of the floor and each wall (see :func:`sample_scene`)."""
    low = np.min([c - r for c, r in circles], axis=0) - 0.03
    high = np.max([c + r for c, r in circles], axis=0) + 0.03
    size = np.maximum(rng.uniform(0.6, 1.6, 2), high - low)
    middle = low - rng.uniform(0, 1, 2) * (size - (high - low)) + size / 2
    thickness, floor = rng.uniform(0.02, 0.05), -rng.uniform(0.65, 0.8)
    parts = [trimesh.creation.box((*size, thickness)).apply_translation((*middle, -thickness / 2))]
    leg, leg_height = rng.uniform(0.03, 0.06), -thickness - floor
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = middle + np.array([sx, sy]) * (size / 2 - leg)
            leg_mesh = trimesh.creation.box((leg, leg, leg_height))
            parts.append(leg_mesh.apply_translation((*corner, floor + leg_height / 2)))
    table = trimesh.util.concatenate(parts)
    reach = rng.uniform(1.7, 3.0, 2)
    floor_mesh = trimesh.creation.box((2 * reach[0] + 1, 2 * reach[1] + 1, 0.02))
    floor_mesh.apply_translation((*centre[:2], floor - 0.01))
    surfaces = [(np.array([[1.0, 0, 0], [0, 1.0, 0]]), floor_mesh)]
    wall_height = 3.0
    for axis in (0, 1):
        for side in (-1, 1):
            extent = [0.02, 0.02, wall_height]
            extent[1 - axis] = 2 * reach[1 - axis] + 1
            wall = trimesh.creation.box(extent)
            position = np.append(centre[:2], floor + wall_height / 2)
            position[axis] += side * reach[axis]
            along = np.zeros(3)
            along[1 - axis] = 1.0
            surfaces.append((np.stack([along, [0.0, 0, -1.0]]), wall.apply_translation(position)))
    textures = [appearance_lib.room_texture(rng, photographs, saturation) for _ in surfaces]
    return table, [(RoomSurface(texture, axes), mesh) for texture, (axes, mesh) in zip(textures, surfaces, strict=True)]


def _distractor_texture(
    catalogue, rng: np.random.Generator, object_coloured: float, photographs: float, saturation: float, plain: float
):
    if object_coloured > 0 and rng.uniform() < object_coloured:
        source = catalogue[int(rng.integers(0, len(catalogue)))]
        palette = appearance_lib.object_palette(source.mesh.visual.vertex_colors, rng)
        return appearance_lib.object_coloured_texture(rng, palette)
    return appearance_lib.distractor_texture(rng, photographs, saturation, plain)


def check_camera_range(distance, elevation_deg) -> None:
    """Raises ``ValueError`` unless ``distance`` (metres, ``0 < min <= max``) and
    ``elevation_deg`` (degrees above the table, ``0 <= min <= max < 90``: straight
    down has no defined image up) are ``(min, max)`` pairs."""
    for name, pair in (("camera distance", distance), ("camera elevation", elevation_deg)):
        if len(tuple(pair)) != 2:
            raise ValueError(f"{name} must be (min, max), got {pair!r}")
    if not 0 < distance[0] <= distance[1]:
        raise ValueError(f"camera distance must be metres with 0 < min <= max, got {tuple(distance)}")
    if not 0 <= elevation_deg[0] <= elevation_deg[1] < 90:
        raise ValueError(f"camera elevation must be degrees with 0 <= min <= max < 90, got {tuple(elevation_deg)}")
