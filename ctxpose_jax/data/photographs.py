"""Real photographs as textures for the randomised appearance.

Procedural pictures (dead leaves, stripes) have some statistics of natural images
but none of their content; photographs bring real surfaces (brick, gravel, grass),
real objects and real clutter into the synthetic frames. The pictures are the
ones scikit-image ships inside its wheel, each in the public domain or under
CC0 (:data:`PHOTOGRAPHS`, from scikit-image's own data documentation); nothing is
downloaded. They need the optional ``photos`` extra (``pip install
'ctxpose-jax[photos]'``).

A texture is a random square crop of a random photograph (a quarter of its short
side to all of it), flipped and turned by a multiple of 90 degrees at random,
resized, grey pictures tinted with a random colour and colour ones given random
channel gains. Deterministic given the rng.
"""

from __future__ import annotations

import functools
import importlib.resources

import cv2
import numpy as np

__all__ = ["PHOTOGRAPHS", "load_photographs", "photograph"]

#: file in scikit-image's ``skimage/data`` -> its licence, as scikit-image's documentation states it
PHOTOGRAPHS = {
    "astronaut.png": "public domain (NASA)",
    "chelsea.png": "CC0 (Stefan van der Walt)",
    "coffee.png": "CC0 (Rachel Michetti)",
    "rocket.jpg": "public domain (SpaceX)",
    "retina.jpg": "CC0 1.0",
    "hubble_deep_field.jpg": "public domain (NASA)",
    "ihc.png": "no known copyright restrictions",
    "brick.png": "CC0 (CC0Textures)",
    "grass.png": "CC0 (CC0Textures)",
    "gravel.png": "CC0 (CC0Textures)",
    "camera.png": "CC0 (Lav Varshney)",
    "coins.png": "no known copyright restrictions",
    "text.png": "public domain",
}


@functools.cache
def load_photographs() -> tuple[np.ndarray, ...]:
    """The photographs of :data:`PHOTOGRAPHS` as ``(H, W, 3)`` float32 RGB in [0, 1]
    (grey ones with three equal channels), read once per process."""
    try:
        folder = importlib.resources.files("skimage") / "data"
    except ModuleNotFoundError as error:
        raise ModuleNotFoundError(
            "photograph textures need scikit-image (the photographs it ships): pip install 'ctxpose-jax[photos]'"
        ) from error
    pictures = []
    for name in PHOTOGRAPHS:
        path = folder / name
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"{path}: photograph missing from the installed scikit-image")
        pictures.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)
    return tuple(pictures)


@functools.cache
def _grey() -> tuple[bool, ...]:
    return tuple(bool(np.all(p[..., 0] == p[..., 1]) and np.all(p[..., 1] == p[..., 2])) for p in load_photographs())


def photograph(rng: np.random.Generator, size: int) -> np.ndarray:
    """A ``(size, size, 3)`` float32 texture in [0, 1] cut from a random photograph."""
    pictures = load_photographs()
    index = int(rng.integers(0, len(pictures)))
    picture = pictures[index]
    h, w = picture.shape[:2]
    side = int(rng.uniform(0.25, 1.0) * min(h, w))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = picture[y : y + side, x : x + side]
    crop = np.rot90(crop, int(rng.integers(0, 4)))
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    interpolation = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    crop = cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interpolation)
    if _grey()[index]:
        tint = rng.uniform(0.3, 1.0, 3).astype(np.float32)
        crop = crop * (tint / tint.max())
    else:
        crop = crop * rng.uniform(0.7, 1.3, 3).astype(np.float32)
    return np.clip(crop, 0, 1).astype(np.float32)
