"""Local rotations at handles carried to the per-face Jacobians by geodesic weights.

Supplementary of the paper, "Complex 3D Deformation Examples", after Yu et al. 2004 (Poisson mesh
editing): the Poisson solve of Eqn. 4 is linear in J, so a rotation given at a handle can be written
into the Jacobians of the faces around it, and the solve then integrates the turned field into a
mesh (limb articulations, large bends, several handles). For each rotating handle k with rotation
ω_k (axis-angle), pivot p_k and fade-out width r_k:

    d_k(f)  = geodesic distance from the handle to face f (mean of its corners; heat method)
    δ_k     = min of d_k over the vertices nearest p_k         the distance from the handle to the pivot
    w_k(f)  = 1 - smoothstep((d_k(f) - δ_k) / r_k)       1 up to the pivot, 0 from δ_k + r_k on
    ω(f)    = Σ_k ŵ_k(f) ω_k,  ŵ = w / max(1, Σ_k w_k)    (handles share a face in proportion)
    J(f)    = exp([ω(f)]ₓ) J_0(f)

A single handle's ω(f) = w(f) ω is the slerp from the identity to its rotation, taken along the
given axis-angle (so a 270° twist fades through 135°, not the short way round); several handles
blend in the rotations' Lie algebra. With the pivot at the handle (the default) δ = 0 and the weight
is 1 - smoothstep(d / r). This J is the initial Jacobian field of ``DeformConfig(init='transforms')``;
the handles' targets are then met by L_h, which only has to translate what the rotations turned.
"""

from __future__ import annotations

import numpy as np

from apap_mi.edit import Edit, rotation_matrix
from apap_mi.geometry.geodesic import HeatGeodesics


def smoothstep(t: np.ndarray) -> np.ndarray:
    """3t² - 2t³ of t clipped to [0, 1]: 0 -> 0, 1 -> 1, zero slope at both ends."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def falloff(d: np.ndarray, pivot_distance: float, radius: float) -> np.ndarray:
    """w = 1 - smoothstep((d - δ) / r): 1 up to the pivot's distance δ, 0 from δ + r on (inf -> 0).

    ``radius`` 0 gives weight 0 everywhere: a handle without a fade-out width turns nothing.
    """
    d = np.asarray(d, dtype=np.float64)
    if radius <= 0:
        return np.zeros_like(d)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(d), 1.0 - smoothstep((d - pivot_distance) / radius), 0.0)


def pivot_distance(d: np.ndarray, V: np.ndarray, pivot: np.ndarray, tolerance: float) -> float:
    """δ: the geodesic distance from the handle to the surface nearest the pivot.

    The smallest d(v) over the vertices v nearest the pivot (within ``tolerance``, e.g. an edge
    length, of the nearest one's distance): for a pivot on the surface the distance to it; for one on
    a limb's axis, to the limb's surface around it; for one inside a thick joint, to the joint's side
    that faces the handle.

    Args:
        d: (V,) geodesic distances from the handle (inf off its component). V: (V, 3) positions.
    """
    reach = np.isfinite(d)
    gap = np.linalg.norm(V[reach] - pivot, axis=1)
    return float(np.min(d[reach][gap <= gap.min() + tolerance]))


def handle_weights(V: np.ndarray, F: np.ndarray, edit: Edit, geodesics: HeatGeodesics | None = None) -> np.ndarray:
    """(K, F) weights w_k(f) of the K rotating handles of ``edit`` (:attr:`Edit.rotating`, in order).

    Args:
        V: (V, 3) source positions (the edit's units). F: (F, 3) faces.
        geodesics: the mesh's :class:`HeatGeodesics`, if already built.
    """
    ks = np.flatnonzero(edit.rotating)
    if len(ks) == 0:
        return np.zeros((0, len(F)))
    geodesics = geodesics or HeatGeodesics(V, F)
    pivots = edit.pivot_points(V)
    h = float(np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).mean())
    W = np.zeros((len(ks), len(F)))
    for row, k in enumerate(ks):
        d = geodesics.distance(edit.handle_ids[k])
        W[row] = falloff(d[F].mean(axis=1), pivot_distance(d, V, pivots[k], tolerance=h), edit.handle_radii[k])
    return W


def blend_rotations(W: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """(F, 3) per-face rotation vectors ω(f) = Σ_k ŵ_k(f) ω_k from weights W (K, F) and rotations (K, 3)."""
    W = np.asarray(W, dtype=np.float64)
    total = W.sum(axis=0)
    W_hat = W / np.maximum(total, 1.0)
    return W_hat.T @ np.asarray(omegas, dtype=np.float64).reshape(-1, 3)


def rotate_jacobians(J0: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """J(f) = R(ω(f)) J_0(f): (F, 3, 3) from J0 (F, 3, 3) and ω (F, 3); bitwise J0 where ω(f) = 0."""
    R = rotation_matrix(omega)
    J = R @ J0
    still = ~np.any(omega != 0, axis=1)
    J[still] = J0[still]
    return J


def transformed_jacobians(V: np.ndarray, F: np.ndarray, edit: Edit, J0: np.ndarray) -> np.ndarray:
    """The blended Jacobian field (F, 3, 3) of the edit's handle rotations (the module's formula).

    ``J0`` (F, 3, 3) are the source's Jacobians; an edit without rotations gives back ``J0`` itself.
    """
    W = handle_weights(V, F, edit)
    if len(W) == 0:
        return np.array(J0, dtype=np.float64, copy=True)
    return rotate_jacobians(np.asarray(J0, dtype=np.float64), blend_rotations(W, edit.handle_rotations[edit.rotating]))
