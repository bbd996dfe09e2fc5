"""Benchmark of the anchored Poisson system (Eqn. 4) and one FirstStage iteration.

For 3D ellipsoids of ~2.5k, ~10k and ~40k vertices and a ~10k-vertex 2D grid: factorisation time
(CHOLMOD supernodal, the default, and cholespy), one raw solve with 3 right-hand sides, and one
stage-1 iteration (L_h + backward + Adam step) three ways, all in the same run:

- ours: as ``deform`` runs it (K_h V* through :class:`~apap_mi.geometry.poisson.RestrictedSolve`,
  fused Adam);
- the official code's path, rebuilt here from its ``PoissonSystem._solve_constrained``: the right-hand
  side as torch sparse products (G^T M, then L^T, plus lambda K_a^T T_a), a cholespy solve in an
  autograd function whose backward is a second solve, the full V into L_h, torch's default Adam;
- a straightforward scipy ``splu`` solve (the older reference).

``iter / raw solve`` is our iteration over one raw 3-rhs solve; ``x official`` the official path's
iteration time over ours.

    python experiments/bench_poisson.py [--repeats 7] [--out experiments/results/bench_poisson.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import splu

import apap_mi  # noqa: F401  (libLLVM before drjit)
from apap_mi.deform import handle_loss
from apap_mi.geometry import Mesh, PoissonSystem, normalize
from apap_mi.geometry.operators import flatten_jacobians, unflatten_jacobians


# The benchmark's inputs, defined here so that the stored timings keep their meaning when test fixtures change.

def ellipsoid_mesh(subdivisions: int) -> Mesh:
    """An icosphere of ``subdivisions`` (10 * 4**s + 2 vertices) stretched to an ellipsoid 1 : 0.8 : 0.6, normalised."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return normalize(Mesh(np.asarray(m.vertices) * np.array([1.0, 0.8, 0.6]), np.asarray(m.faces), name="ellipsoid"))


def grid_mesh(n: int, jitter: float, seed: int = 0) -> Mesh:
    """A planar (z = 0) square of n x n quads, two triangles each, inner vertices jittered by ``jitter / n``, normalised."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="xy")
    V = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)
    inner = (V[:, 0] > 0) & (V[:, 0] < 1) & (V[:, 1] > 0) & (V[:, 1] < 1)
    V[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) / n
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return normalize(Mesh(V, F, name="grid"))


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


class SplSolve(torch.autograd.Function):
    """The reference: scipy splu of the same A, rhs assembled with scipy, backward with a second splu solve."""

    @staticmethod
    def forward(ctx, J, T_a, ref):
        ctx.ref = ref
        rhs = ref["R"] @ flatten_jacobians(J.detach().numpy())  # one precomputed product L^T G^T M
        rhs[ref["anchors"]] += ref["lam"] * T_a.detach().numpy()
        return torch.from_numpy(ref["lu"].solve(rhs))

    @staticmethod
    def backward(ctx, g):
        ref = ctx.ref
        y = ref["lu"].solve(g.numpy())
        gJ = unflatten_jacobians(ref["R"].T @ y)
        return torch.from_numpy(np.ascontiguousarray(gJ)), None, None


class _CholespySolveLayer(torch.autograd.Function):
    """The official code's solve layer: x = A^{-1} b with a cholespy factor, backward a second solve."""

    @staticmethod
    def forward(ctx, b, solver):
        ctx.solver = solver
        x = torch.empty_like(b)
        solver.solve(b.detach().contiguous(), x)
        return x

    @staticmethod
    def backward(ctx, g):
        y = torch.empty_like(g)
        ctx.solver.solve(g.contiguous(), y)
        return y, None


def official_style_solve(system: PoissonSystem):
    """V*(J, T_a) computed as the official code does (see the module docstring), from our matrices."""
    from cholespy import CholeskySolverD, MatrixType

    def sparse(m):
        m = m.tocoo()
        return torch.sparse_coo_tensor(np.vstack([m.row, m.col]), m.data, m.shape, dtype=torch.float64,
                                       check_invariants=False).coalesce()

    GtM, Lt = sparse(system.G.T @ system.M), sparse(system.L.T)
    n_a = len(system.anchor_ids)
    Kt = sparse(sp.csr_matrix((np.ones(n_a), (system.anchor_ids, np.arange(n_a))), shape=(len(system.V0), n_a)))
    A = system.A.tocoo()
    solver = CholeskySolverD(A.shape[0], torch.as_tensor(A.row, dtype=torch.int32), torch.as_tensor(A.col, dtype=torch.int32),
                             torch.as_tensor(A.data, dtype=torch.float64), MatrixType.COO)
    lam = system.anchor_weight

    def solve(J, T_a):
        j = J.transpose(1, 2).reshape(-1, 3).contiguous()
        rhs = torch.sparse.mm(Lt, torch.sparse.mm(GtM, j)) + lam * torch.sparse.mm(Kt, T_a)
        return _CholespySolveLayer.apply(rhs, solver)

    return solve


def bench_mesh(name: str, mesh, repeats: int) -> dict:
    anchors = [int(np.argmin(mesh.V[:, 1]))]
    handle = int(np.argmax(mesh.V[:, 1]))
    t = time.perf_counter()
    system = PoissonSystem(mesh.V, mesh.F, anchors)
    t_build = time.perf_counter() - t
    t_factor = median_time(lambda: PoissonSystem(mesh.V, mesh.F, anchors), max(1, repeats // 3))
    t_factor_cholespy = median_time(lambda: PoissonSystem(mesh.V, mesh.F, anchors, backend="cholespy"), max(1, repeats // 3))
    fast = PoissonSystem(mesh.V, mesh.F, anchors, backend="cholespy")
    rhs = np.random.default_rng(0).normal(size=(len(mesh.V), 3))
    t_raw = median_time(lambda: fast._factor.solve(rhs), repeats)

    T_h = torch.as_tensor(mesh.V[[handle]] + [0, 0.1, 0])
    h_ids = torch.tensor([handle])
    T_a = system.anchor_positions
    restricted = system.restricted([handle])

    def make_iteration(solve, fused: bool, rows=None):
        J = system.J0.clone().requires_grad_(True)
        opt = torch.optim.Adam([J], lr=1e-3, fused=fused)

        def step():
            V = solve(J, T_a)
            loss = handle_loss(V, rows, T_h)
            opt.zero_grad()
            loss.backward()
            opt.step()

        return step

    t_iter = median_time(make_iteration(restricted.solve, fused=True), repeats)
    t_iter_official = median_time(make_iteration(official_style_solve(fast), fused=False, rows=h_ids), repeats)
    ref = {"R": (system.L.T @ system.G.T @ system.M).tocsr(), "anchors": system.anchor_ids, "lam": system.anchor_weight}
    t = time.perf_counter()
    ref["lu"] = splu(system.A.tocsc())
    t_factor_ref = time.perf_counter() - t
    t_iter_ref = median_time(make_iteration(lambda J, T: SplSolve.apply(J, T, ref), fused=False, rows=h_ids), repeats)
    return {
        "mesh": name, "vertices": len(mesh.V), "faces": len(mesh.F), "backend": system.backend,
        "build_s": t_build, "factorise_s": t_factor, "cholespy_factorise_s": t_factor_cholespy,
        "raw_solve_3rhs_s": t_raw, "stage1_iter_s": t_iter, "iter_over_raw_solve": t_iter / t_raw,
        "official_iter_s": t_iter_official, "speedup_vs_official": t_iter_official / t_iter,
        "scipy_factorise_s": t_factor_ref, "scipy_iter_s": t_iter_ref, "speedup_vs_scipy": t_iter_ref / t_iter,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, as deform with the embedded prior)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "bench_poisson.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = [("ellipsoid-2.5k", ellipsoid_mesh(4)), ("ellipsoid-10k", ellipsoid_mesh(5)),
             ("ellipsoid-40k", ellipsoid_mesh(6)), ("grid2d-10k", grid_mesh(100, jitter=0.3))]
    rows = [bench_mesh(name, m, args.repeats) for name, m in cases]
    header = (f"{'mesh':16} {'V':>6} {'factor s':>9} {'cholespy s':>10} {'solve s':>9} {'iter s':>9} {'iter/solve':>10} "
              f"{'official s':>10} {'x official':>10} {'scipy s':>9} {'x scipy':>8}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['mesh']:16} {r['vertices']:6d} {r['factorise_s']:9.4f} {r['cholespy_factorise_s']:10.4f} "
              f"{r['raw_solve_3rhs_s']:9.4f} {r['stage1_iter_s']:9.4f} {r['iter_over_raw_solve']:10.2f} "
              f"{r['official_iter_s']:10.4f} {r['speedup_vs_official']:9.2f}x {r['scipy_iter_s']:9.4f} {r['speedup_vs_scipy']:7.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "torch": torch.__version__, "machine": platform.machine(),
            "threads": torch.get_num_threads(), "repeats": args.repeats}
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
