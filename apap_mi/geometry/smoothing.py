"""Smooth updates of the Jacobian field: the Large Steps preconditioner (Nicolet et al. 2021) on faces.

Large Steps replaces a gradient g of vertex positions by (I + lambda L)^{-1} g, which damps its high
frequencies so that a noisy gradient moves the surface smoothly. Alg. 1 optimises one Jacobian J_f per
face, so the same operator is built on the face graph (faces sharing an edge are neighbours):

    g_J  <-  (I + lambda L_F)^{-1} g_J,        L_F = D - A  (combinatorial Laplacian of the face graph),

applied to each of the nine entries of J. lambda is set from a smoothing length ell in mesh units,
lambda = (ell / h)^2 with h the mean distance between the centroids of neighbouring faces, so the same
ell smooths a coarse and a fine mesh of one shape alike. The operator is symmetric positive definite;
it is factorised once (the Poisson system's Cholesky backend) and each call is one solve with 9
right-hand sides.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch


def face_adjacency(F: np.ndarray) -> np.ndarray:
    """(E, 2) pairs of faces that share an edge (each pair once, i < j); non-manifold edges pair all."""
    F = np.asarray(F, dtype=np.int64)
    edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(F)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    new_run = np.ones(len(edges), dtype=bool)
    new_run[1:] = np.any(edges[1:] != edges[:-1], axis=1)
    starts = np.flatnonzero(new_run)
    lengths = np.diff(np.append(starts, len(edges)))
    two = starts[lengths == 2]  # manifold interior edges: one pair each, vectorised
    pairs = [np.stack([owner[two], owner[two + 1]], axis=1)]
    for s, n in zip(starts[lengths > 2], lengths[lengths > 2]):  # non-manifold edges: every pair of owners
        run = owner[s:s + n]
        a, b = np.triu_indices(n, 1)
        pairs.append(np.stack([run[a], run[b]], axis=1))
    pairs = np.sort(np.concatenate(pairs), axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0)


def face_graph_laplacian(n_faces: int, pairs: np.ndarray) -> sp.csr_matrix:
    """L_F = D - A of the face graph with unit edge weights."""
    i, j = pairs[:, 0], pairs[:, 1]
    A = sp.coo_matrix((np.ones(2 * len(pairs)), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n_faces, n_faces)).tocsr()
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


def smoothing_weight(V: np.ndarray, F: np.ndarray, pairs: np.ndarray, length: float) -> float:
    """lambda = (length / h)^2, h = mean centroid distance of neighbouring faces."""
    if len(pairs) == 0:
        return 0.0
    c = np.asarray(V, dtype=np.float64)[np.asarray(F)].mean(axis=1)
    h = float(np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1).mean())
    return (length / h) ** 2 if h > 0 else 0.0


class JacobianSmoother:
    """g -> (I + lambda L_F)^{-1} g for per-face fields (F, ...), e.g. the gradient of J (F, 3, 3).

    ``length`` 0 is the identity (no factorisation).
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, length: float, backend: str = "auto"):
        from apap_mi.geometry.poisson import factorize

        if not (length >= 0 and np.isfinite(length)):
            raise ValueError(f"smoothing length must be a finite number >= 0, got {length}")
        self.n_faces = len(F)
        self.length = float(length)
        pairs = face_adjacency(F)
        self.lam = smoothing_weight(V, F, pairs, length) if length > 0 else 0.0
        self._factor = None
        if self.lam > 0:
            A = sp.identity(self.n_faces, format="csr") + self.lam * face_graph_laplacian(self.n_faces, pairs)
            self._factor, self.backend = factorize(A, backend, many_solves=True)  # one solve per iteration

    def __call__(self, g: torch.Tensor) -> torch.Tensor:
        if g.shape[0] != self.n_faces:
            raise ValueError(f"expected a per-face field of {self.n_faces} rows, got shape {tuple(g.shape)}")
        if self._factor is None:
            return g
        flat = g.detach().reshape(self.n_faces, -1).cpu().numpy().astype(np.float64)
        out = self._factor.solve(flat)
        return torch.as_tensor(out, dtype=g.dtype, device=g.device).reshape(g.shape)
