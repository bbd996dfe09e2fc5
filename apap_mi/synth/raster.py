"""A small numpy z-buffer rasteriser for orthographic views: silhouettes, part-colour images, renders.

It needs no renderer and no GPU, so metrics (silhouette IoU) and the 2D side views of APAP-Synth work
anywhere. Orthographic camera on +z looking along -z with +y up (the project's 2D rig): a point
(x, y, z) lands at image column (x - x0) / pixel and row (y1 - y) / pixel; larger z is in front.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CHUNK = 2_000_000
"""Candidate (triangle, pixel) pairs tested at once; bounds the memory of :func:`rasterize`."""


@dataclass(frozen=True)
class Window:
    """The square of the xy plane an image covers: ``[x0, x0 + size] x [y0, y0 + size]``."""

    x0: float
    y0: float
    size: float

    @staticmethod
    def around(*point_sets: np.ndarray, margin: float = 0.05) -> "Window":
        """The smallest square (plus ``margin`` of its side on each edge) containing every (N, >=2) set."""
        P = np.concatenate([np.asarray(p)[:, :2] for p in point_sets])
        lo, hi = P.min(axis=0), P.max(axis=0)
        size = float(np.max(hi - lo)) * (1 + 2 * margin) or 1.0
        c = 0.5 * (lo + hi)
        return Window(float(c[0] - size / 2), float(c[1] - size / 2), size)

    def to_pixels(self, X: np.ndarray, resolution: int) -> np.ndarray:
        """(N, 2) pixel coordinates (column, row), row 0 at the top, of points ``X`` (N, >=2)."""
        s = resolution / self.size
        return np.column_stack([(X[:, 0] - self.x0) * s, (self.y0 + self.size - X[:, 1]) * s])

    def to_plane(self, P: np.ndarray, resolution: int) -> np.ndarray:
        """Inverse of :meth:`to_pixels`: (N, 2) xy of pixel coordinates ``P`` (N, 2)."""
        s = self.size / resolution
        return np.column_stack([self.x0 + P[:, 0] * s, self.y0 + self.size - P[:, 1] * s])


def rasterize(P: np.ndarray, F: np.ndarray, depth: np.ndarray, resolution: int):
    """Front-most triangle per pixel centre.

    Args:
        P: (V, 2) pixel coordinates (column, row) of the vertices.
        F: (F, 3) triangles.
        depth: (V,) larger is closer to the camera.
        resolution: the image is ``resolution x resolution``.

    Returns:
        face (R, R) int64 index of the visible triangle (-1 for background) and
        bary (R, R, 3) float64 barycentric coordinates of the pixel centre in it.
    """
    R = int(resolution)
    F = np.asarray(F, dtype=np.int64)
    A, B, C = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    lo = np.minimum(np.minimum(A, B), C)
    hi = np.maximum(np.maximum(A, B), C)
    # pixel centres c + 0.5 inside the triangle's box
    j0 = np.clip(np.ceil(lo[:, 0] - 0.5), 0, R).astype(np.int64)
    j1 = np.clip(np.floor(hi[:, 0] - 0.5), -1, R - 1).astype(np.int64)
    i0 = np.clip(np.ceil(lo[:, 1] - 0.5), 0, R).astype(np.int64)
    i1 = np.clip(np.floor(hi[:, 1] - 0.5), -1, R - 1).astype(np.int64)
    nx = np.maximum(j1 - j0 + 1, 0)
    ny = np.maximum(i1 - i0 + 1, 0)
    count = nx * ny
    area = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
    count[np.abs(area) < 1e-12] = 0  # edge-on triangles cover no pixel

    pix_all, tri_all, bary_all, z_all = [], [], [], []
    ends = np.cumsum(count)
    start_tri = 0
    while start_tri < len(F):  # chunks of about _CHUNK candidate pixels
        base = ends[start_tri - 1] if start_tri else 0
        stop_tri = max(int(np.searchsorted(ends, base + _CHUNK, side="right")), start_tri + 1)
        pix, tri, W = _covered_pixels(np.arange(start_tri, stop_tri), (A, B, C), area, (j0, i0, nx), count, R)
        pix_all.append(pix)
        tri_all.append(tri)
        bary_all.append(W)
        z_all.append((W * depth[F[tri]]).sum(axis=1))
        start_tri = stop_tri
    return _front_most(pix_all, tri_all, bary_all, z_all, R)


def _covered_pixels(tris, corners, area, boxes, count, R: int):
    """(pixel index, triangle, barycentric (N, 3)) of the pixel centres that the triangles ``tris`` cover.

    Each triangle is tried at the ``count`` pixel centres of its box (first column ``j0``, first row
    ``i0``, ``nx`` columns).
    """
    A, B, C = corners
    j0, i0, nx = boxes
    c = count[tris]
    tri = np.repeat(tris, c)
    local = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
    jj = j0[tri] + local % np.maximum(nx[tri], 1)
    ii = i0[tri] + local // np.maximum(nx[tri], 1)
    px, py = jj + 0.5, ii + 0.5
    # barycentric coordinates from signed sub-areas (either orientation)
    a, b, cc = A[tri], B[tri], C[tri]
    w0 = (b[:, 0] - px) * (cc[:, 1] - py) - (b[:, 1] - py) * (cc[:, 0] - px)
    w1 = (cc[:, 0] - px) * (a[:, 1] - py) - (cc[:, 1] - py) * (a[:, 0] - px)
    w2 = (a[:, 0] - px) * (b[:, 1] - py) - (a[:, 1] - py) * (b[:, 0] - px)
    W = np.column_stack([w0, w1, w2]) / area[tri, None]
    inside = np.all(W >= -1e-9, axis=1)
    return ii[inside] * R + jj[inside], tri[inside], W[inside]


def _front_most(pix_all, tri_all, bary_all, z_all, R: int):
    """(R, R) face and (R, R, 3) barycentric images: per pixel, the covering triangle of largest depth."""
    face = -np.ones(R * R, dtype=np.int64)
    bary = np.zeros((R * R, 3))
    if pix_all:
        pix, tri, W, z = (np.concatenate(x) for x in (pix_all, tri_all, bary_all, z_all))
        order = np.lexsort((-z, pix))  # per pixel, the closest first
        pix, tri, W = pix[order], tri[order], W[order]
        first = np.ones(len(pix), dtype=bool)
        first[1:] = pix[1:] != pix[:-1]
        face[pix[first]] = tri[first]
        bary[pix[first]] = W[first]
    return face.reshape(R, R), bary.reshape(R, R, 3)


def view_rotation(yaw_deg: float = 0.0, elevation_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rotation taking world points into the camera frame of a view from yaw/elevation.

    The object turns by ``yaw_deg`` about +y (right-handed), then by ``elevation_deg`` about +x, so a
    positive elevation shows its top as if the camera looked down from above.
    """
    a, e = np.radians(yaw_deg), np.radians(elevation_deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return Rx @ Ry


def silhouette(V: np.ndarray, F: np.ndarray, window: Window, resolution: int) -> np.ndarray:
    """(R, R) bool mask of the orthographic xy projection of the triangles (V, 3) or (V, 2)."""
    P = window.to_pixels(V, resolution)
    face, _ = rasterize(P, F, np.zeros(len(V)), resolution)
    return face >= 0


def render(
    mesh,
    resolution: int = 64,
    yaw_deg: float = 0.0,
    elevation_deg: float = 0.0,
    window: Window | None = None,
    background=(1.0, 1.0, 1.0),
    shade: bool | None = None,
) -> np.ndarray:
    """(R, R, 3) float32 unlit (2D) or simply shaded (3D) orthographic render from vertex colours.

    The default window is the square [-0.6, 0.6]^2 (a normalised mesh in any canonical view fits).
    ``shade`` (default: True for 3D meshes) darkens faces turned away from the camera, so a 3D render
    shows its form; textures are not sampled (the vertex colours stand in for them).
    """
    R = int(resolution)
    window = window or Window(-0.6, -0.6, 1.2)
    X = mesh.V @ view_rotation(yaw_deg, elevation_deg).T
    face, bary = rasterize(window.to_pixels(X, R), mesh.F, X[:, 2], R)
    colors = mesh.vertex_colors().astype(np.float64)
    hit = face >= 0
    img = np.tile(np.asarray(background, dtype=np.float64), (R, R, 1))
    f = face[hit]
    rgb = (bary[hit][:, :, None] * colors[mesh.F[f]]).sum(axis=1)
    if shade if shade is not None else not mesh.is_planar:
        n = np.cross(X[mesh.F[:, 1]] - X[mesh.F[:, 0]], X[mesh.F[:, 2]] - X[mesh.F[:, 0]])
        nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-30)
        rgb *= (0.45 + 0.55 * nz[f])[:, None]
    img[hit] = rgb
    return img.astype(np.float32)
