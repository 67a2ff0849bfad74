"""Randomised appearance for synthetic frames (domain randomisation).

The ``"randomised"`` appearance of :class:`~ctxpose_jax.synth.writer.GenerationConfig`:
what a segmenter trained on synthetic frames must not rely on, drawn anew per scene or
frame, as in Tobin et al. (2017) and the BOP challenge's PBR training images:

* table textures: a plain, wooden or tiled board with printed sheets (dead-leaves
  pictures, stripes) and, at random, a ring of black and white fiducial squares like
  the boards LineMOD and many lab scenes are recorded on;
* background: a dead-leaves picture (overlapping discs and rectangles with a
  power-law size distribution, whose statistics resemble natural images;
  Baradad et al., 2021, "Learning to see by looking at noise");
* optionally real photographs (:mod:`ctxpose_jax.data.photographs`) in place of a
  share of the procedural pictures: background, the table's sheets, distractors;
* distractor textures: each distractor painted with its own picture (dead leaves,
  stripes, checks) wrapped around it; optionally in the colours of the annotated
  objects (:func:`object_coloured_texture`), so that colour alone does not tell an
  object from the clutter;
* light: colour of the light and the ambient, direction, strength of the highlights;
* camera: white balance, exposure and gamma, Gaussian or motion blur, sensor noise
  and JPEG artefacts.

Textures are images in ``[0, 1]`` looked up by surface coordinates (metres), so the
same scene looks the same from every view. Everything is deterministic given the rng.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from ctxpose_jax.data import photographs as photographs_lib
from ctxpose_jax.lib3d import render

__all__ = [
    "TEXTURE_SIZE",
    "SurfaceTexture",
    "dead_leaves",
    "stripes",
    "check_saturation",
    "random_picture",
    "table_texture",
    "distractor_texture",
    "PLAIN_DISTRACTORS",
    "plain_texture",
    "room_texture",
    "background_picture",
    "object_palette",
    "object_coloured_texture",
    "look_up",
    "look_up_wrapped",
    "LightStyle",
    "sample_light",
    "shade",
    "camera_effects",
]

TEXTURE_SIZE = 512  #: pixels of a texture's side
#: the probability that a distractor wears one plain colour rather than a picture (the generator's default)
PLAIN_DISTRACTORS = 0.25


class SurfaceTexture(NamedTuple):
    image: np.ndarray  #: (S, S, 3) float32 albedo in [0, 1]
    extent: float  #: metres covered by the image's side (it repeats beyond)


def _colour(rng: np.random.Generator, saturation=(0.0, 1.0), value=(0.05, 1.0)) -> np.ndarray:
    hsv = np.uint8([[[rng.uniform(0, 179), rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _colour8(rng: np.random.Generator, saturation: float = 1.0) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in _colour(rng, (0.0, saturation)))


def check_saturation(saturation: float) -> None:
    """Refuses a largest HSV saturation outside [0, 1]."""
    if not 0.0 <= saturation <= 1.0:
        raise ValueError(f"saturation must be in [0, 1], got {saturation}")


def dead_leaves(
    rng: np.random.Generator,
    size: int = TEXTURE_SIZE,
    shapes: int = 400,
    palette: np.ndarray | None = None,
    saturation: float = 1.0,
) -> np.ndarray:
    """A ``(size, size, 3)`` float32 dead-leaves picture: ``shapes`` discs and rotated
    rectangles of random colours, radii drawn from ``p(r) ~ r^-3`` between 1/100 and
    1/4 of the side, painted one over the other.

    ``palette``: ``(N, 3)`` RGB colours in [0, 1] to draw each shape's colour from
    (default: any colour, its HSV saturation uniform in ``[0, saturation]``)."""
    check_saturation(saturation)
    if palette is None:
        draw_colour = lambda rng: _colour8(rng, saturation)
    else:
        palette = np.asarray(palette, np.float32)
        if palette.ndim != 2 or palette.shape[1] != 3 or len(palette) == 0:
            raise ValueError(f"palette must have shape (N, 3) with N > 0, got {palette.shape}")
        draw_colour = lambda rng: tuple(int(round(255 * c)) for c in _palette_colour(rng, palette))
    canvas = np.empty((size, size, 3), np.uint8)
    canvas[:] = draw_colour(rng)
    r_min, r_max = size / 100.0, size / 4.0
    # Inverse-CDF sampling of p(r) ~ r^-3 on [r_min, r_max].
    u = rng.uniform(0, 1, shapes)
    radii = 1.0 / np.sqrt(1 / r_min**2 - u * (1 / r_min**2 - 1 / r_max**2))
    for r in np.sort(radii)[::-1]:  # large shapes first, small ones on top
        cx, cy = rng.uniform(0, size, 2)
        colour = draw_colour(rng)
        if rng.uniform() < 0.5:
            cv2.circle(canvas, (int(cx), int(cy)), max(int(r), 1), colour, -1, cv2.LINE_AA)
        else:
            box = ((float(cx), float(cy)), (float(2 * r), float(2 * r * rng.uniform(0.3, 1.0))), rng.uniform(0, 180))
            cv2.fillPoly(canvas, [np.round(cv2.boxPoints(box)).astype(np.int32)], colour, cv2.LINE_AA)
    return canvas.astype(np.float32) / 255.0


def stripes(rng: np.random.Generator, size: int = TEXTURE_SIZE, saturation: float = 1.0) -> np.ndarray:
    """Stripes or checks of two to four random colours (HSV saturation uniform in
    ``[0, saturation]``) at a random scale and angle."""
    check_saturation(saturation)
    colours = np.stack([_colour(rng, (0.0, saturation)) for _ in range(int(rng.integers(2, 5)))])
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    angle = rng.uniform(0, np.pi)
    period = rng.uniform(size / 40, size / 4)
    u = (x * np.cos(angle) + y * np.sin(angle)) / period
    index = np.floor(u).astype(np.int64)
    if rng.uniform() < 0.5:  # checks
        v = (-x * np.sin(angle) + y * np.cos(angle)) / period
        index = index + np.floor(v).astype(np.int64)
    return colours[index % len(colours)]


def random_picture(
    rng: np.random.Generator, size: int = TEXTURE_SIZE, photographs: float = 0.0, saturation: float = 1.0
) -> np.ndarray:
    """A dead-leaves picture (two times in three) or stripes, with some grain; with
    probability ``photographs`` a crop of a real photograph instead
    (:func:`~ctxpose_jax.data.photographs.photograph`; at 0 no random number is drawn
    for it). ``saturation``: the largest HSV saturation of the drawn colours
    (photographs keep theirs; at 1 the colours are drawn unscaled)."""
    if photographs > 0 and rng.uniform() < photographs:
        picture = photographs_lib.photograph(rng, size)
    elif rng.uniform() < 2 / 3:
        picture = dead_leaves(rng, size, saturation=saturation)
    else:
        picture = stripes(rng, size, saturation)
    grain = rng.uniform(0, 0.08) * rng.standard_normal((size // 8, size // 8, 1)).astype(np.float32)
    picture = picture + cv2.resize(grain, (size, size), interpolation=cv2.INTER_LINEAR)[..., None]
    return np.clip(picture, 0, 1)


def _fiducial_ring(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``image`` with a white frame of black squares (each with a small white
    pattern) around a random rectangle: LineMOD's recording board."""
    size = image.shape[0]
    canvas = np.round(image * 255).astype(np.uint8)
    cell = int(rng.uniform(size / 28, size / 14))
    cols, rows = int(rng.integers(6, 11)), int(rng.integers(6, 11))
    x0 = int(rng.uniform(0, max(size - cols * cell, 1)))
    y0 = int(rng.uniform(0, max(size - rows * cell, 1)))
    white = (int(rng.uniform(200, 255)),) * 3
    keep = canvas[y0 + cell : y0 + (rows - 1) * cell, x0 + cell : x0 + (cols - 1) * cell].copy()
    cv2.rectangle(canvas, (x0, y0), (x0 + cols * cell, y0 + rows * cell), white, -1)
    canvas[y0 + cell : y0 + (rows - 1) * cell, x0 + cell : x0 + (cols - 1) * cell] = keep
    margin, step = cell // 8, (cell - 2 * (cell // 8)) / 5
    for i in range(cols):
        for j in range(rows):
            if 0 < i < cols - 1 and 0 < j < rows - 1:
                continue
            ax, ay = x0 + i * cell + margin, y0 + j * cell + margin
            cv2.rectangle(canvas, (ax, ay), (ax + cell - 2 * margin, ay + cell - 2 * margin), (8, 8, 8), -1)
            for p, q in zip(*np.nonzero(rng.uniform(size=(3, 3)) < 0.35), strict=True):
                cx, cy = int(ax + (1 + p) * step), int(ay + (1 + q) * step)
                cv2.rectangle(canvas, (cx, cy), (int(cx + step), int(cy + step)), white, -1)
    return canvas.astype(np.float32) / 255.0


def table_texture(rng: np.random.Generator, photographs: float = 0.0, saturation: float = 1.0) -> SurfaceTexture:
    """The table of one scene: a plain, wooden or tiled board (about 1 m across,
    repeating), with up to five printed sheets and, one time in two, a fiducial ring.
    ``photographs``: the probability that a sheet is a photograph (:func:`random_picture`);
    ``saturation``: the colours' saturation scale (1: unscaled; the wood's
    range 0.3-0.8 and every other colour's 0-1 are multiplied by it)."""
    check_saturation(saturation)
    size = TEXTURE_SIZE
    kind = rng.integers(0, 3)
    if kind == 0:
        image = np.empty((size, size, 3), np.float32)
        image[:] = _colour(rng, (0.0, saturation), value=(0.2, 1.0))
    elif kind == 1:  # wood grain
        y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
        grain = 0.5 + 0.5 * np.sin(rng.uniform(40, 160) * y + rng.uniform(1, 6) * np.sin(rng.uniform(3, 12) * x))
        wood = (0.3 * saturation, 0.8 * saturation)
        a, b = _colour(rng, wood, (0.3, 0.9)), _colour(rng, wood, (0.1, 0.6))
        image = grain[..., None] * a + (1 - grain[..., None]) * b
    else:
        image = stripes(rng, size, saturation)
    image = np.ascontiguousarray(image, np.float32)
    for _ in range(int(rng.integers(0, 6))):
        w, h = (int(v) for v in rng.uniform(size / 6, size / 2.5, 2))
        sheet = random_picture(rng, 256, photographs, saturation)
        sheet = cv2.resize(sheet, (w, h), interpolation=cv2.INTER_AREA)
        x, y = int(rng.integers(0, size - w)), int(rng.integers(0, size - h))
        image[y : y + h, x : x + w] = sheet
    if rng.uniform() < 0.5:
        image = _fiducial_ring(image, rng)
    return SurfaceTexture(image, float(rng.uniform(0.6, 1.4)))


def distractor_texture(
    rng: np.random.Generator, photographs: float = 0.0, saturation: float = 1.0, plain: float = PLAIN_DISTRACTORS
) -> SurfaceTexture:
    """A distractor's paint: a plain colour (with probability ``plain``, by default one
    time in four) or a picture, wrapped around it (:func:`look_up_wrapped`) at a random
    scale; ``photographs``: the probability that the picture is a photograph,
    ``saturation`` the drawn colours' largest HSV saturation (:func:`random_picture`)."""
    check_saturation(saturation)
    if not 0.0 <= plain <= 1.0:
        raise ValueError(f"plain must be a probability in [0, 1], got {plain}")
    if rng.uniform() < plain:
        return plain_texture(rng, saturation)
    return SurfaceTexture(random_picture(rng, 256, photographs, saturation), float(rng.uniform(0.05, 0.4)))


def plain_texture(rng: np.random.Generator, saturation: float = 1.0) -> SurfaceTexture:
    """One colour (HSV saturation up to ``saturation``, any value)."""
    image = np.empty((8, 8, 3), np.float32)
    image[:] = _colour(rng, (0.0, saturation))
    return SurfaceTexture(image, 1.0)


def room_texture(rng: np.random.Generator, photographs: float = 0.0, saturation: float = 1.0) -> SurfaceTexture:
    """A floor's or a wall's surface: a plain colour, stripes or dead leaves (one
    in three each), 1-3 m an image side, with up to three pictures hung on it (posters,
    a monitor's screen; ``photographs``: the probability that one is a photograph)."""
    check_saturation(saturation)
    size = TEXTURE_SIZE
    kind = rng.integers(0, 3)
    if kind == 0:
        image = np.empty((size, size, 3), np.float32)
        image[:] = _colour(rng, (0.0, saturation))
    elif kind == 1:
        image = stripes(rng, size, saturation)
    else:
        image = dead_leaves(rng, size, saturation=saturation)
    image = np.ascontiguousarray(image, np.float32)
    for _ in range(int(rng.integers(0, 4))):
        w, h = (int(v) for v in rng.uniform(size / 8, size / 3, 2))
        picture = cv2.resize(random_picture(rng, 256, photographs, saturation), (w, h), interpolation=cv2.INTER_AREA)
        x, y = int(rng.integers(0, size - w)), int(rng.integers(0, size - h))
        image[y : y + h, x : x + w] = picture
    return SurfaceTexture(image, float(rng.uniform(1.0, 3.0)))


def background_picture(
    rng: np.random.Generator, size: int, photographs: float = 0.0, saturation: float = 1.0
) -> np.ndarray:
    """The ``(size, size, 3)`` picture behind the scene: dead leaves (colours' HSV
    saturation up to ``saturation``), or with probability ``photographs`` a photograph
    (at 0 no random number is drawn for the choice; at 1 the colours are unscaled)."""
    if photographs > 0 and rng.uniform() < photographs:
        return photographs_lib.photograph(rng, size)
    return dead_leaves(rng, size, saturation=saturation)


def object_palette(vertex_colours: np.ndarray, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """``(size, 3)`` float32 RGB colours in [0, 1] drawn from an object's ``(V, 3 or 4)``
    uint8 vertex colours (its albedo, as the renderer reads it)."""
    colours = np.asarray(vertex_colours)
    if colours.ndim != 2 or colours.shape[1] not in (3, 4) or len(colours) == 0:
        raise ValueError(f"vertex_colours must have shape (V, 3) or (V, 4) with V > 0, got {colours.shape}")
    return colours[rng.integers(0, len(colours), size), :3].astype(np.float32) / 255.0


def _palette_colour(rng: np.random.Generator, palette: np.ndarray) -> np.ndarray:
    """One palette colour, its brightness and each channel jittered by a few per cent."""
    colour = palette[rng.integers(0, len(palette))] * rng.uniform(0.85, 1.15) + rng.normal(0, 0.03, 3)
    return np.clip(colour, 0, 1).astype(np.float32)


def object_coloured_texture(rng: np.random.Generator, palette: np.ndarray) -> SurfaceTexture:
    """A distractor's paint in an annotated object's colours (``palette``, see
    :func:`object_palette`): one colour of it (one time in four) or a dead-leaves
    picture of its colours, wrapped around the distractor at a random scale. Clutter
    the colour of the duck or the eggbox makes the segmenter look at shapes."""
    if rng.uniform() < 0.25:
        image = np.empty((8, 8, 3), np.float32)
        image[:] = _palette_colour(rng, palette)
        return SurfaceTexture(image, 1.0)
    return SurfaceTexture(dead_leaves(rng, 256, palette=palette), float(rng.uniform(0.05, 0.4)))


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, repeating look-up of ``image`` at ``(u, v)`` in pixels."""
    shape, n = np.shape(u), np.size(u)
    width = 1024  # OpenCV's maps must stay below 32767 pixels a side
    rows = -(-n // width) if n else 0
    pad = lambda a: np.pad(np.ravel(a).astype(np.float32), (0, rows * width - n)).reshape(rows, width)
    s = image.shape[0]
    if n == 0:
        return np.zeros((*shape, 3), np.float32)
    out = cv2.remap(image, pad(np.mod(u, s)), pad(np.mod(v, s)), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n].reshape(*shape, 3)


def look_up(texture: SurfaceTexture, xy: np.ndarray) -> np.ndarray:
    """``(..., 3)`` albedo of a planar texture at ``(..., 2)`` surface coordinates (metres)."""
    scale = texture.image.shape[0] / texture.extent
    return _sample(texture.image, xy[..., 0] * scale, xy[..., 1] * scale)


def look_up_wrapped(texture: SurfaceTexture, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` albedo at ``(N, 3)`` model-frame points (metres) of a texture wrapped
    around the model's z axis: ``u`` follows the angle (one turn is the image's
    width), ``v`` the height (``extent`` metres per image side)."""
    scale = texture.image.shape[0] / texture.extent
    angle = np.arctan2(points[:, 1], points[:, 0])
    return _sample(texture.image, angle / (2 * np.pi) * texture.image.shape[0], points[:, 2] * scale)


class LightStyle(NamedTuple):
    direction: np.ndarray  #: (3,) camera frame, from the surfaces towards the light
    colour: np.ndarray  #: (3,) RGB gain of the light
    ambient_colour: np.ndarray  #: (3,) RGB gain of the ambient light
    intensity: float
    ambient: float
    specular: float
    shininess: float


def sample_light(rng: np.random.Generator) -> LightStyle:
    """A light from anywhere in front of the camera's half-space, tinted warm to cool."""
    direction = np.array([rng.normal(0, 0.8), rng.normal(-0.3, 0.7), -1.0], np.float32)
    tint = lambda spread: np.clip(1 + rng.normal(0, spread, 3), 0.6, 1.4).astype(np.float32)
    return LightStyle(
        direction,
        tint(0.12),
        tint(0.08),
        float(rng.uniform(0.4, 1.1)),
        float(rng.uniform(0.1, 0.5)),
        float(rng.uniform(0.0, 0.6)),
        float(rng.uniform(5, 60)),
    )


def shade(
    rendered: render.SceneRender, albedo: np.ndarray, style: LightStyle, lit: np.ndarray | None = None
) -> np.ndarray:
    """:func:`ctxpose_jax.lib3d.render.shade` of ``albedo`` (H, W, 3) under the light ``style``
    (:func:`sample_light`); ``lit``: the cast shadows' light fraction, as there."""
    return render.shade(
        rendered,
        albedo,
        style.direction,
        intensity=np.float32(style.intensity),
        ambient=np.float32(style.ambient),
        specular=style.specular,
        shininess=style.shininess,
        light_colour=style.colour,
        ambient_colour=style.ambient_colour,
        lit=lit,
    )


def camera_effects(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A consumer RGB camera's look on a linear ``(H, W, 3)`` float image in [0, 1]
    (roughly; values may overshoot): white balance and exposure, gamma, blur
    (Gaussian, or a short motion streak), noise, then 8 bits and JPEG artefacts.
    Returns uint8 RGB."""
    image = rgb * (rng.uniform(0.8, 1.2, 3) * rng.uniform(0.6, 1.5)).astype(np.float32)
    image = np.clip(image, 0, 1) ** np.float32(rng.uniform(0.7, 1.4))
    blur = rng.uniform()
    if blur < 0.4:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.5))
    elif blur < 0.55:
        length = int(rng.integers(3, 8))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        rotation = cv2.getRotationMatrix2D((length / 2 - 0.5, length / 2 - 0.5), rng.uniform(0, 180), 1.0)
        kernel = cv2.warpAffine(kernel, rotation, (length, length))
        image = cv2.filter2D(image, -1, kernel / max(kernel.sum(), 1e-6))
    image = image + rng.uniform(0.0, 0.04) * rng.standard_normal(image.shape, dtype=np.float32)
    out = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    if rng.uniform() < 0.7:
        quality = int(rng.integers(30, 96))
        ok, encoded = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1])
    return out
