"""Geodesic distances over a triangle mesh by the heat method (Crane, Weischedel & Wardetzky 2013).

    (M_v + t L_c) u = δ_s                 heat flowed from the source s for a short time t
    X = -∇u / |∇u|                         per face: the direction of growing distance
    L_c φ = ∇·X                            the distance φ whose gradient best matches X

with L_c = ½ L the cotangent Laplacian (L = GᵀMG of :mod:`apap_mi.geometry.operators`, whose M holds
double areas), M_v the lumped vertex areas and t = h², h the mean edge length (the paper's choice).
The divergence is the weak one, GᵀM X, so the last step is the normal equation of
min_φ Σ_f A_f |∇φ - X|². Both matrices are factorised once per mesh; each source costs two solves.
On a surface with boundary the heat step is the mean of its Neumann and Dirichlet solutions, as the
paper recommends (either alone bends the distance near the boundary).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from apap_mi.geometry.mesh import boundary_vertices, double_areas, face_components
from apap_mi.geometry.operators import grad, laplacian, mass


class HeatGeodesics:
    """Geodesic distance from any vertex of a mesh, by the heat method (factorised once).

    Args:
        V: (V, 3) positions. F: (F, 3) faces.
        t: heat time step; None -> h², h the mean edge length.

    Vertices on another connected component than the source get distance ``inf``.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, t: float | None = None):
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        n = len(V)
        self.V, self.F = V, F
        self.G = grad(V, F)
        self._M = mass(V, F)
        L_c = 0.5 * laplacian(self.G, self._M)
        used = np.zeros(n, dtype=bool)
        used[F.ravel()] = True
        vertex_area = np.zeros(n)
        np.add.at(vertex_area, F.ravel(), np.repeat(double_areas(V, F) / 6.0, 3))
        vertex_area[~used] = 1.0  # unreferenced vertices: an identity row, never reached
        E = V[F[:, [1, 2, 0]]] - V[F]
        h = float(np.linalg.norm(E, axis=2).mean())
        self.t = h * h if t is None else float(t)
        A = (sp.diags(vertex_area) + self.t * L_c).tocsc()
        self._heat_neumann = splu(A)
        self.boundary = boundary_vertices(F, n)
        self._interior = np.flatnonzero(~self.boundary)
        self._heat_dirichlet = splu(A[self._interior][:, self._interior].tocsc()) if self.boundary.any() else None
        # L_c is singular once per component: pin one vertex of each (φ is shifted afterwards anyway)
        self.labels = face_components(F, n)
        pinned = np.array([np.flatnonzero((self.labels == c) & used)[0] for c in np.unique(self.labels[used])])
        pinned = np.concatenate([pinned, np.flatnonzero(~used)])
        self._free = np.setdiff1d(np.arange(n), pinned)
        self._poisson = splu(L_c[self._free][:, self._free].tocsc())
        self._used = used

    def heat(self, source: int) -> np.ndarray:
        """(V,) u: the heat of a unit impulse at ``source`` after time t (mean of both boundary conditions)."""
        delta = np.zeros(len(self.V))
        delta[source] = 1.0
        u = self._heat_neumann.solve(delta)
        if self._heat_dirichlet is not None:
            u_d = np.zeros(len(self.V))
            u_d[self._interior] = self._heat_dirichlet.solve(delta[self._interior])
            u = 0.5 * (u + u_d)
        return u

    def distance(self, source: int) -> np.ndarray:
        """(V,) geodesic distance from vertex ``source`` (0 there, inf on other components)."""
        source = int(source)
        if not 0 <= source < len(self.V) or not self._used[source]:
            raise ValueError(f"source {source} is not a vertex of a face of the mesh")
        g = (self.G @ self.heat(source)).reshape(-1, 3)
        norm = np.linalg.norm(g, axis=1)
        X = np.where(norm[:, None] > 0, -g / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
        b = self.G.T @ (0.5 * (self._M @ X.reshape(-1)))  # weak divergence Gᵀ A X (A: face areas)
        phi = np.zeros(len(self.V))
        phi[self._free] = self._poisson.solve(b[self._free])
        same = (self.labels == self.labels[source]) & self._used
        d = np.full(len(self.V), np.inf)
        d[same] = phi[same] - phi[source]
        return np.maximum(d, 0.0)


def heat_geodesic_distance(V: np.ndarray, F: np.ndarray, source: int, t: float | None = None) -> np.ndarray:
    """(V,) geodesic distance from vertex ``source`` over the mesh (V, F), by the heat method.

    One source; for several on the same mesh build :class:`HeatGeodesics` once.
    """
    return HeatGeodesics(V, F, t).distance(source)
