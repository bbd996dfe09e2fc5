"""Differentiable Poisson solve from per-face Jacobians to vertices (paper Eqns. 2-4).

    (L^T L + lambda K_a^T K_a) V = L^T G^T M J + lambda K_a^T T_a            (Eqn. 4)

A (V x V) is assembled and factorised once per source mesh and anchor set; each solve and each
backward pass is one triangular solve pair with that factor.
"""

from __future__ import annotations

import atexit
import warnings
import weakref

import numpy as np
import scipy.sparse as sp
import torch

from apap_mi.geometry.mesh import MeshError, face_components
from apap_mi.geometry.operators import flatten_jacobians, grad, jacobians, laplacian, mass, unflatten_jacobians


class _ScipyFactor:
    """Fallback factorisation (sparse LU) used when cholespy is unavailable or refuses A."""

    def __init__(self, A: sp.spmatrix):
        from scipy.sparse.linalg import splu

        self._lu = splu(A.tocsc())

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b)


class _CholespyFactor:
    """CHOLMOD's factor through cholespy (a native object).

    Autograd graphs keep the system, and so this factor, alive through their saved context; a graph
    still referenced by a script's globals at exit outlives the nanobind module, which then reports the
    factor as leaked. :func:`_release_native_factors` frees every live factor first, at exit.
    """

    _live: "weakref.WeakSet[_CholespyFactor]" = weakref.WeakSet()

    def __init__(self, A: sp.spmatrix):
        from cholespy import CholeskySolverD, MatrixType

        A = A.tocoo()
        self._n = A.shape[0]
        self._solver = CholeskySolverD(
            self._n,
            np.ascontiguousarray(A.row, dtype=np.int32),
            np.ascontiguousarray(A.col, dtype=np.int32),
            np.ascontiguousarray(A.data, dtype=np.float64),
            MatrixType.COO,
        )
        _CholespyFactor._live.add(self)

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.empty_like(b)
        self._solver.solve(b, x)
        return x


class _CholmodFactor:
    """CHOLMOD's Cholesky factor through cvxopt (its supernodal factorisation where the fill is large).

    Measured on the 164k-vertex ellipsoid of ``experiments/bench_scale.py`` (2 cores): it factorises A
    in about 4 s where cholespy takes 23 s, but solves 3 right-hand sides in 0.35 s where cholespy
    takes 0.15 s. So it is the factor of runs that solve little (the FirstStage solves only K_h V*,
    :class:`RestrictedSolve`), and :meth:`PoissonSystem.switch_to_fast_solves` trades it for
    cholespy's before many solves. Only the lower triangle of A is read.
    """

    def __init__(self, A: sp.spmatrix):
        import cvxopt
        from cvxopt import cholmod

        A = sp.tril(A).tocoo()
        self._A = cvxopt.spmatrix(A.data.astype(np.float64), A.row.astype(np.int64), A.col.astype(np.int64), A.shape)
        self._factor = cholmod.symbolic(self._A)
        cholmod.numeric(self._A, self._factor)

    def solve(self, b: np.ndarray) -> np.ndarray:
        import cvxopt
        from cvxopt import cholmod

        b = np.asarray(b, dtype=np.float64)
        x = cvxopt.matrix(np.asfortranarray(b.reshape(len(b), -1)))
        cholmod.solve(self._factor, x)
        return np.asarray(x).reshape(b.shape)


@atexit.register
def _release_native_factors() -> None:
    for factor in list(_CholespyFactor._live):
        factor._solver = None


FACTOR_BACKENDS = ("auto", "cholespy", "cholmod", "scipy")
_FACTORS = {"cholespy": _CholespyFactor, "cholmod": _CholmodFactor, "scipy": _ScipyFactor}


def factorize(A: sp.spmatrix, backend: str = "auto", many_solves: bool = True):
    """(factor with ``.solve(b)``, backend name) of the symmetric positive definite ``A``.

    backend 'auto': cholespy where many solves follow (its solve is the fastest here), CHOLMOD
    supernodal through cvxopt where few do (its factorisation is), each falling back to the other
    and then to scipy's sparse LU, with a warning. A named backend is used or raises.
    """
    if backend not in FACTOR_BACKENDS:
        raise ValueError(f"backend must be one of {FACTOR_BACKENDS}, got {backend!r}")
    if backend != "auto":
        return _FACTORS[backend](A), backend
    order = ("cholespy", "cholmod") if many_solves else ("cholmod", "cholespy")
    for name in order:
        try:
            return _FACTORS[name](A), name
        except Exception as exc:  # noqa: BLE001 - any refusal falls back, loudly
            warnings.warn(f"{name} could not factorise the system ({exc}); trying the next backend", stacklevel=3)
    return _ScipyFactor(A), "scipy"


class _Solve(torch.autograd.Function):
    """V = A^{-1} (R vec(J) + lambda K_a^T T_a); backward is one more solve with the same factor."""

    @staticmethod
    def forward(ctx, J, T_a, system: "PoissonSystem"):
        ctx.system = system
        return system._solve_raw(J, T_a)

    @staticmethod
    def backward(ctx, grad_V):
        s: PoissonSystem = ctx.system
        y = s._apply_inverse(grad_V)  # A symmetric: A^{-T} = A^{-1}
        grad_J = grad_T = None
        if ctx.needs_input_grad[0]:
            # d/dJ of <y, R vec(J)> = R^T y, laid out back as (F, 3, 3)
            gJ = unflatten_jacobians(s._apply_rhs_transpose(s._numpy(y)))
            grad_J = torch.as_tensor(np.ascontiguousarray(gJ), device=grad_V.device, dtype=grad_V.dtype)
            if s.planar:
                grad_J = grad_J * s._planar_mask
        if ctx.needs_input_grad[1]:
            grad_T = s.anchor_weight * y[s._anchor_t]
        return grad_J, grad_T, None


class PoissonSystem:
    """Prefactorised anchored Poisson system of a source mesh (Eqn. 4).

    Args:
        V0: (V, 3) source positions (normalised units).
        F: (F, 3) faces.
        anchor_ids: (V_a,) indices of the anchor vertices K_a (at least one per connected component),
            each once. Anchor targets (``solve``'s T_a, ``anchor_positions``) follow this order.
        anchor_weight: lambda of Eqn. 3.
        planar: keep z = 0 (2D meshes); defaults to "all of V0 has z = 0".
        backend: "auto" (CHOLMOD supernodal through cvxopt, the fastest factorisation; then cholespy,
            then scipy, with a warning), "cholmod", "cholespy" or "scipy". See
            :meth:`switch_to_fast_solves` for runs that solve many times.

    Attributes:
        G (3F, V), M (3F, 3F), L (V, V) as scipy sparse; J0: torch float64 (F, 3, 3) source Jacobians.
    """

    def __init__(
        self,
        V0: np.ndarray,
        F: np.ndarray,
        anchor_ids,
        anchor_weight: float = 1.0,
        planar: bool | None = None,
        backend: str = "auto",
        device: str | torch.device = "cpu",
    ):
        V0 = np.asarray(V0, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        anchor_ids = np.asarray(anchor_ids, dtype=np.int64).reshape(-1)
        if len(anchor_ids) == 0:
            raise MeshError("at least one anchor vertex is needed: without anchors V is defined up to a translation")
        if anchor_ids.min() < 0 or anchor_ids.max() >= len(V0):
            raise MeshError(f"anchor indices must lie in [0, {len(V0)}), got {anchor_ids.min()}..{anchor_ids.max()}")
        if len(np.unique(anchor_ids)) != len(anchor_ids):
            raise MeshError("an anchor vertex is listed twice; list each once (its target goes in the same row)")
        if anchor_weight <= 0:
            raise ValueError(f"anchor_weight (lambda) must be > 0, got {anchor_weight}")
        check_anchored_components(F, len(V0), anchor_ids)

        self.V0 = V0
        self.F = F
        self.anchor_ids = anchor_ids
        self.anchor_weight = float(anchor_weight)
        self.planar = bool(np.all(V0[:, 2] == 0)) if planar is None else bool(planar)
        self.device = torch.device(device)

        self.G = grad(V0, F)
        self.M = mass(V0, F)
        self.L = laplacian(self.G, self.M)
        nV = len(V0)
        K_a = sp.csr_matrix((np.ones(len(anchor_ids)), (np.arange(len(anchor_ids)), anchor_ids)), shape=(len(anchor_ids), nV))
        self.A = (self.L.T @ self.L + self.anchor_weight * (K_a.T @ K_a)).tocsc()
        # rhs = L^T (G^T M) vec(J) + lambda K_a^T T_a, applied as a chain of the sparse factors
        # (far fewer non-zeros than the product R = L^T G^T M, which couples 2-rings).
        self._GtM = (self.G.T @ self.M).tocsr()  # (V, 3F)
        self._MG = self._GtM.T.tocsr()  # (3F, V)
        self._Lt = self.L.T.tocsr()
        self._factor, self.backend = factorize(self.A, backend, many_solves=False)
        self._auto_backend = backend == "auto"
        self._anchor_t = torch.as_tensor(anchor_ids, device=self.device)
        self._planar_mask = torch.ones(3, 3, dtype=torch.float64, device=self.device)
        self._planar_mask[2, :] = 0.0  # row 2 = dz/dx_i: a 2D mesh never leaves z = 0
        self.J0 = torch.as_tensor(jacobians(self.G, V0), dtype=torch.float64, device=self.device)
        if self.planar:
            self.J0 = self.J0 * self._planar_mask

    @property
    def anchor_positions(self) -> torch.Tensor:
        """(V_a, 3) source positions of the anchors, T_a of Eqn. 3 for a pure deformation."""
        return torch.as_tensor(self.V0[self.anchor_ids], dtype=torch.float64, device=self.device)

    # -- raw numerics ------------------------------------------------------------------------
    @staticmethod
    def _numpy(x: torch.Tensor) -> np.ndarray:
        return x.detach().to("cpu", torch.float64).numpy()

    def _apply_rhs(self, j: np.ndarray) -> np.ndarray:
        """R j = L^T G^T M j for j (3F, k): the Jacobian part of Eqn. 4's right-hand side."""
        return self._Lt @ (self._GtM @ j)

    def _apply_rhs_transpose(self, y: np.ndarray) -> np.ndarray:
        """R^T y = M G L y for y (V, k)."""
        return self._MG @ (self.L @ y)

    def _apply_inverse(self, b: torch.Tensor) -> torch.Tensor:
        x = self._factor.solve(self._numpy(b))
        return torch.as_tensor(x, device=b.device, dtype=torch.float64)

    def _solve_raw(self, J: torch.Tensor, T_a: torch.Tensor) -> torch.Tensor:
        if self.planar:
            J = J * self._planar_mask
        rhs = self._apply_rhs(flatten_jacobians(self._numpy(J)))
        rhs[self.anchor_ids] += self.anchor_weight * self._numpy(T_a)
        V = torch.as_tensor(self._factor.solve(rhs), device=J.device, dtype=torch.float64)
        return V

    # -- public ------------------------------------------------------------------------------
    def solve(self, J: torch.Tensor, anchor_targets: torch.Tensor | None = None) -> torch.Tensor:
        """V* of Eqn. 4, differentiable in ``J`` (F, 3, 3) and ``anchor_targets`` T_a (V_a, 3).

        Returns (V, 3) float64 on J's device. Anchor targets default to the anchors' source positions.
        """
        if J.shape != (len(self.F), 3, 3):
            raise ValueError(f"J must have shape ({len(self.F)}, 3, 3), got {tuple(J.shape)}")
        if anchor_targets is None:
            anchor_targets = self.anchor_positions
        if anchor_targets.shape != (len(self.anchor_ids), 3):
            raise ValueError(f"anchor_targets must have shape ({len(self.anchor_ids)}, 3), got {tuple(anchor_targets.shape)}")
        J = J.to(torch.float64)
        anchor_targets = anchor_targets.to(device=J.device, dtype=torch.float64)
        return _Solve.apply(J, anchor_targets, self)

    def switch_to_fast_solves(self) -> None:
        """Before many full solves (the SecondStage: two per iteration), trade an automatically chosen
        CHOLMOD factor for cholespy's, whose solve is about twice as fast (a second factorisation,
        once; the solutions agree to rounding). A named backend is kept."""
        if self._auto_backend and self.backend == "cholmod":
            try:
                self._factor, self.backend = _CholespyFactor(self.A), "cholespy"
            except Exception as exc:  # noqa: BLE001 - keep the working factor
                warnings.warn(f"cholespy could not factorise the system ({exc}); keeping CHOLMOD's", stacklevel=2)

    def restricted(self, ids, max_bytes: int = 2**29) -> RestrictedSolve | None:
        """A :class:`RestrictedSolve` for the vertices ``ids``, or None where its W (3F x k float64)
        would take more than ``max_bytes`` (many ids on a large mesh: use :meth:`solve`)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) == 0 or ids.min() < 0 or ids.max() >= len(self.V0):
            raise ValueError(f"ids must be a non-empty list of vertex indices in [0, {len(self.V0)})")
        if 3 * len(self.F) * len(ids) * 8 > max_bytes:
            return None
        return RestrictedSolve(self, ids)


class _RestrictedSolve(torch.autograd.Function):
    """V*[ids] = W^T vec(J) + lambda Z_a^T T_a with W = R^T Z and Z = A^{-1} K^T solved once (see
    :class:`RestrictedSolve`); backward is two dense products, no triangular solve."""

    @staticmethod
    def forward(ctx, J, T_a, rs: "RestrictedSolve"):
        ctx.rs = rs
        s = rs.system
        if s.planar:
            J = J * s._planar_mask
        j = flatten_jacobians(J)  # (3F, 3) in G's row order
        return rs._W.T @ j + rs._lam_Za.T @ T_a

    @staticmethod
    def backward(ctx, grad_out):
        rs: RestrictedSolve = ctx.rs
        s = rs.system
        grad_J = grad_T = None
        if ctx.needs_input_grad[0]:
            grad_J = unflatten_jacobians(rs._W @ grad_out)
            if s.planar:
                grad_J = grad_J * s._planar_mask
        if ctx.needs_input_grad[1]:
            grad_T = rs._lam_Za @ grad_out
        return grad_J, grad_T, None


class RestrictedSolve:
    """V* of Eqn. 4 at a few vertices only, for losses that read nothing else (L_h of the FirstStage).

    V*[K] = K A^{-1} (R vec(J) + lambda K_a^T T_a) = W^T vec(J) + lambda Z_a^T T_a, where
    Z = A^{-1} K^T (V x k) takes one solve with k right-hand sides, once, W = R^T Z (3F x k) and
    Z_a = Z[K_a]. Each call and each backward pass is then a dense product with W, where a full
    solve is a triangular solve pair with the factor of A: the same values (to float rounding) at a
    fraction of the cost on large meshes. Build it with :meth:`PoissonSystem.restricted`.
    """

    def __init__(self, system: "PoissonSystem", ids: np.ndarray):
        self.system = system
        self.ids = np.asarray(ids, dtype=np.int64)
        K = np.zeros((len(system.V0), len(self.ids)))
        K[self.ids, np.arange(len(self.ids))] = 1.0
        Z = system._factor.solve(K)  # A symmetric: A^{-1} K^T, column by column
        as_tensor = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float64, device=system.device)  # noqa: E731
        self._W = as_tensor(system._apply_rhs_transpose(Z))  # (3F, k)
        self._lam_Za = as_tensor(system.anchor_weight * Z[system.anchor_ids])  # (A, k)

    def solve(self, J: torch.Tensor, anchor_targets: torch.Tensor | None = None) -> torch.Tensor:
        """(k, 3) float64: rows ``ids`` of :meth:`PoissonSystem.solve`'s result, differentiable alike."""
        s = self.system
        if J.shape != (len(s.F), 3, 3):
            raise ValueError(f"J must have shape ({len(s.F)}, 3, 3), got {tuple(J.shape)}")
        if anchor_targets is None:
            anchor_targets = s.anchor_positions
        J = J.to(device=self._W.device, dtype=torch.float64)
        return _RestrictedSolve.apply(J, anchor_targets.to(device=J.device, dtype=torch.float64), self)


def check_anchored_components(F: np.ndarray, n_vertices: int, anchor_ids: np.ndarray) -> None:
    """Raise a :class:`MeshError` naming every connected component that has no anchor.

    Without an anchor a component's position is undetermined and Eqn. 4's matrix is singular.
    """
    labels = face_components(F, n_vertices)
    used = np.zeros(n_vertices, dtype=bool)
    used[F.ravel()] = True
    comps = np.unique(labels[used])
    anchored = set(np.unique(labels[anchor_ids]).tolist())
    missing = [c for c in comps if c not in anchored]
    if missing:
        sizes = {int(c): int(np.sum(labels[used] == c)) for c in missing}
        desc = ", ".join(f"component {c} ({n} vertices, e.g. vertex {int(np.flatnonzero(labels == c)[0])})" for c, n in sizes.items())
        raise MeshError(
            f"the mesh has {len(comps)} connected components and {len(missing)} of them contain no anchor: {desc}. "
            "Each component needs at least one anchor vertex, otherwise its position is undetermined "
            "(the Poisson matrix is singular). Add an anchor on each, or drop floating parts with "
            "drop_floating=True / --drop-floating."
        )
