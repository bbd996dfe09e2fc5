"""Differential operators on triangle meshes (paper Sec. 3.1).

Row layout of the gradient operator: row ``3 f + i`` of ``G`` is the i-th spatial component of the
gradient on face f. For a vertex function ``X`` (V, k), ``(G X)`` reshaped to (F, 3, k) holds per-face
gradients, and the per-face Jacobian of the map x -> V(x) is its transpose ``J_f[k, i] = dV_k/dx_i``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from apap_mi.geometry.mesh import double_areas


def grad(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Per-face gradient of piecewise-linear vertex functions.

    Args:
        V: (V, 3) positions. F: (F, 3) faces.
    Returns:
        G: (3F, V) sparse; exact on linear functions restricted to each face's plane.
    """
    v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(v1 - v0, v2 - v0)
    dblA = np.linalg.norm(n, axis=1)
    if np.any(dblA <= 0):
        raise ValueError("degenerate (zero-area) faces: clean the mesh first (apap_mi.geometry.clean)")
    u = n / dblA[:, None]
    # grad of the hat function of corner i: (u x e_i) / (2A), e_i the edge opposite i (CCW)
    edges = (v2 - v1, v0 - v2, v1 - v0)
    nF = len(F)
    rows, cols, vals = [], [], []
    for i, e in enumerate(edges):
        g = np.cross(u, e) / dblA[:, None]  # (F, 3)
        for c in range(3):
            rows.append(3 * np.arange(nF) + c)
            cols.append(F[:, i])
            vals.append(g[:, c])
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * nF, len(V))
    )


def mass(V: np.ndarray, F: np.ndarray) -> sp.dia_matrix:
    """M: (3F, 3F) diagonal of per-face double areas, repeated for the three gradient components.

    The double-area scaling (not the area) is the official APAP/NJF convention; it sets the balance
    between the Poisson term and the anchor weight lambda in Eqn. 3.
    """
    return sp.diags(np.repeat(double_areas(V, F), 3))


def laplacian(G: sp.spmatrix, M: sp.spmatrix) -> sp.csr_matrix:
    """L = G^T M G: (V, V) symmetric positive semi-definite cotangent Laplacian (scaled by 2)."""
    return (G.T @ M @ G).tocsr()


def jacobians(G: sp.spmatrix, V: np.ndarray) -> np.ndarray:
    """J = (G V) as (F, 3, 3) per-face Jacobians, ``J[f, k, i] = dV_k/dx_i`` (Eqn. 1)."""
    return np.ascontiguousarray(unflatten_jacobians(G @ V))


def flatten_jacobians(J):
    """Inverse of :func:`jacobians`' layout: (F, 3, 3) -> (3F, 3) in G's row order (numpy or torch)."""
    return J.swapaxes(1, 2).reshape(-1, 3)


def unflatten_jacobians(j):
    """(3F, 3) in G's row order -> (F, 3, 3) in :func:`jacobians`' layout (numpy or torch; a view)."""
    return j.reshape(-1, 3, 3).swapaxes(1, 2)
