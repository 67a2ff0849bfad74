"""A z-buffer triangle rasteriser in NumPy, independent of the ray caster.

:mod:`ctxpose_jax.lib3d.render` finds each pixel's surface by casting a ray (Embree);
this module finds it the other way round, by projecting every triangle and
filling the pixels it covers, nearest depth first, as OpenGL and the BOP toolkit's
renderer do. It is the second renderer of :mod:`ctxpose_jax.synth.crosscheck`, so
that a model can be checked on pictures whose every pixel was computed by other
code than the pictures it learned from.

Camera: OpenCV pinhole, looking along +z, x right, y down. Pixel ``(col, row)``
samples the image point ``(col + 0.5, row + 0.5)`` of the projection ``K X / Z``
(the BOP toolkit's convention; the ray caster samples ``(col, row)``, half a pixel
away: under 1 mm at 1 m). Depths are along the optical axis, in the vertices' unit.
Triangles with a vertex nearer than ``near`` are dropped, not clipped: scenes built
for it are meshed finely enough that those lie outside the image.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Raster", "rasterise"]


class Raster(NamedTuple):
    """What a rasterised image shows at each pixel."""

    depth: np.ndarray  #: (H, W) float64 depth along the optical axis, 0 where nothing is drawn
    face: np.ndarray  #: (H, W) int64 index of the drawn triangle, -1 where none
    #: (H, W, 3) perspective-correct barycentric coordinates of the drawn point in its triangle
    barycentric: np.ndarray


def rasterise(
    vertices: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    near: float = 0.05,
    max_fragments: int = 40_000_000,
) -> Raster:
    """Draws the triangles ``faces`` (F, 3) of ``vertices`` (V, 3, camera frame).

    Every triangle is drawn from both sides. A pixel is covered when its sample point
    lies inside the projected triangle or on its edge; of the triangles covering it,
    the nearest wins (ties: the lower triangle index).

    Raises:
      ValueError: on shapes other than (V, 3), (F, 3) and (3, 3), on face indices
        outside the vertices, or when the triangles' screen boxes would cover more than
        ``max_fragments`` pixels (a mesh too coarse for its distance).
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    K = np.asarray(K, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be integers of shape (F, 3), got {faces.dtype} {faces.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces index vertices 0..{len(vertices) - 1}, got {faces.min()}..{faces.max()}")
    depth = np.zeros((height, width))
    face_of = np.full((height, width), -1, np.int64)
    bary = np.zeros((height, width, 3))
    z_vertex = vertices[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        # Pixel-index coordinates: pixel (c, r) samples (c + 0.5, r + 0.5).
        sx = K[0, 0] * vertices[:, 0] / z_vertex + K[0, 1] * vertices[:, 1] / z_vertex + K[0, 2] - 0.5
        sy = K[1, 1] * vertices[:, 1] / z_vertex + K[1, 2] - 0.5
    index = np.flatnonzero(np.all(z_vertex[faces] > near, axis=1))
    tri = faces[index]
    x, y = sx[tri], sy[tri]
    c0 = np.maximum(np.ceil(x.min(1)), 0).astype(np.int64)
    c1 = np.minimum(np.floor(x.max(1)), width - 1).astype(np.int64)
    r0 = np.maximum(np.ceil(y.min(1)), 0).astype(np.int64)
    r1 = np.minimum(np.floor(y.max(1)), height - 1).astype(np.int64)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    w, h = c1 - c0 + 1, r1 - r0 + 1
    drawn = (w > 0) & (h > 0) & (np.abs(area) > 1e-12)
    index, tri, x, y, c0, r0, w, h, area = (a[drawn] for a in (index, tri, x, y, c0, r0, w, h, area))
    counts = w * h
    total = int(counts.sum())
    if total > max_fragments:
        raise ValueError(f"the triangles cover {total} candidate pixels (max_fragments={max_fragments})")
    if total == 0:
        return Raster(depth, face_of, bary)
    owner = np.repeat(np.arange(len(index)), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    col = c0[owner] + local % w[owner]
    row = r0[owner] + local // w[owner]
    xo, yo = x[owner], y[owner]
    # Edge functions: b_k is the signed area of the sub-triangle opposite vertex k.
    b = np.empty((total, 3))
    for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
        b[:, k] = (xo[:, j] - xo[:, i]) * (row - yo[:, i]) - (col - xo[:, i]) * (yo[:, j] - yo[:, i])
    b /= area[owner][:, None]
    inside = np.all(b >= -1e-9, axis=1)
    owner, col, row, b = owner[inside], col[inside], row[inside], b[inside]
    inverse_z = b / z_vertex[tri[owner]]
    z = 1.0 / inverse_z.sum(1)
    pixel = row * width + col
    order = np.lexsort((index[owner], z, pixel))
    first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]]
    depth.ravel()[pixel[first]] = z[first]
    face_of.ravel()[pixel[first]] = index[owner[first]]
    bary.reshape(-1, 3)[pixel[first]] = inverse_z[first] * z[first, None]
    return Raster(depth, face_of, bary)
