"""Distances between a result and a shape: handle error, Chamfer, silhouette 1 - IoU, the unit box."""

from __future__ import annotations

import numpy as np

from apap_mi.geometry.mesh import Mesh
from apap_mi.geometry.mesh import unit_box as box_map
from apap_mi.synth.raster import Window, silhouette


def handle_error(V: np.ndarray, handle_ids: np.ndarray, targets: np.ndarray) -> float:
    """Mean distance between the handles V[K_h] (H, 3) and their targets T_h (H, 3)."""
    V = np.asarray(V, dtype=np.float64)
    handle_ids = np.asarray(handle_ids, dtype=np.int64).reshape(-1)
    targets = np.asarray(targets, dtype=np.float64).reshape(len(handle_ids), -1)
    return float(np.linalg.norm(V[handle_ids, : targets.shape[1]] - targets, axis=1).mean())


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly distributed over the surface area, from ``default_rng(seed)``.

    The same seed on two meshes with the same faces gives points at the same barycentric
    coordinates of the same faces, so identical shapes yield identical samples.
    """
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    A = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    if A.sum() <= 0:
        raise ValueError("the mesh has zero surface area; nothing to sample")
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=n, p=A / A.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform in the triangle: (1 - s, s (1 - r2), s r2)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return np.einsum("nk,nkd->nd", w, V[F[f]])


def point_surface_distance(X: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(N,) distance from each point of ``X`` (N, 3) to the closest point of the surface (V, F)."""
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(X, dtype=np.float64), V, F)[0])


def chamfer(V_a: np.ndarray, F_a: np.ndarray, V_b: np.ndarray, F_b: np.ndarray, n: int = 10000, seed: int = 0) -> float:
    """Symmetric Chamfer distance between two surfaces, from ``n`` area-uniform samples of each.

    ½ (mean over samples a of A of d(a, B) + mean over samples b of B of d(b, A)), with d the
    distance to the other SURFACE (not to its samples), so there is no sampling floor: the value is 0
    (up to rounding) for the same shape however it is triangulated. Unsquared, in the meshes' units;
    samples use a fixed seed, so the value is reproducible.
    """
    V_a, F_a = np.asarray(V_a, dtype=np.float64), np.asarray(F_a, dtype=np.int64)
    V_b, F_b = np.asarray(V_b, dtype=np.float64), np.asarray(F_b, dtype=np.int64)
    X = sample_surface(V_a, F_a, n, seed)
    Y = sample_surface(V_b, F_b, n, seed + 1)
    return 0.5 * float(point_surface_distance(X, V_b, F_b).mean() + point_surface_distance(Y, V_a, F_a).mean())


def as_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of a :class:`Mesh` or of a (V, F) pair, as float64 and int64 arrays."""
    if isinstance(mesh, Mesh):
        return mesh.V, mesh.F
    V, F = mesh
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)


def silhouette_iou_distance(mesh_a, mesh_b, resolution: int = 1024) -> float:
    """1 - IoU of the orthographic xy silhouettes (the 2D rig's view) of two meshes in one frame.

    Args:
        mesh_a, mesh_b: :class:`Mesh` or (V, F) pairs, in the same units (e.g. a result and the
            intended target in the source's frame).
        resolution: pixels across the common square window around both. Thin parts need many: at
            256 pixels a table top is a few rows thick and one row more or less moves 1 - IoU by 0.1.
    """
    Va, Fa = as_arrays(mesh_a)
    Vb, Fb = as_arrays(mesh_b)
    window = Window.around(Va, Vb, margin=0.02)
    A = silhouette(Va, Fa, window, resolution)
    B = silhouette(Vb, Fb, window, resolution)
    union = np.logical_or(A, B).sum()
    return float(1.0 - np.logical_and(A, B).sum() / union) if union else 0.0


def unit_box(V: np.ndarray, planar: bool) -> np.ndarray:
    """(V, 3) vertices in their own unit cube, or in their own unit square in xy (``planar``: z is left as it is).

    The map of :func:`apap_mi.geometry.mesh.unit_box` (largest extent 1, the box's centre at the
    origin) applied to the points. Shapes compared or scored in their own unit box are compared as
    shapes, whatever their size: a taller table is still a table.
    """
    V = np.asarray(V, dtype=np.float64)
    k = 2 if planar else 3
    out = V.copy()
    out[:, :k] = box_map(V[:, :k], what="the shape").to_unit(V[:, :k])
    return out
