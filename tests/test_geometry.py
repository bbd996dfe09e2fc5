"""Operators and the anchored Poisson solve (paper Eqns. 1-4)."""

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from apap_mi.geometry import PoissonSystem, grad, jacobians, laplacian, mass
from apap_mi.geometry.mesh import MeshError, double_areas
from conftest import grid_mesh, sphere_mesh


@pytest.mark.parametrize("make", [lambda: sphere_mesh(2), lambda: grid_mesh(6, jitter=0.3)])
def test_laplacian_identities(make):
    m = make()
    G, M = grad(m.V, m.F), mass(m.V, m.F)
    L = laplacian(G, M)
    assert abs(L - (G.T @ M @ G)).max() < 1e-12
    assert abs(L - L.T).max() < 1e-12
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-10
    # positive semi-definite: x^T L x >= 0 for random x
    x = np.random.default_rng(0).normal(size=(len(m.V), 4))
    assert np.all(np.einsum("vk,vk->k", x, L @ x) > -1e-10)


def test_mass_is_repeated_double_area():
    m = sphere_mesh(1)
    d = mass(m.V, m.F).diagonal()
    np.testing.assert_allclose(d, np.repeat(double_areas(m.V, m.F), 3))


def test_laplacian_matches_cotangent_formula():
    """G^T M G equals twice the cotangent Laplacian (with the double-area mass convention)."""
    m = sphere_mesh(1)
    L = laplacian(grad(m.V, m.F), mass(m.V, m.F)).toarray()
    ref = np.zeros_like(L)
    for f in m.F:
        for k in range(3):
            i, j, o = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
            a, b = m.V[i] - m.V[o], m.V[j] - m.V[o]
            cot = a @ b / np.linalg.norm(np.cross(a, b))
            ref[i, j] -= cot
            ref[j, i] -= cot
            ref[i, i] += cot
            ref[j, j] += cot
    np.testing.assert_allclose(L, ref, atol=1e-10)


def test_gradient_exact_on_linear_functions():
    m = sphere_mesh(2)
    G = grad(m.V, m.F)
    a = np.array([0.3, -1.2, 0.7])
    g = (G @ (m.V @ a + 0.5)).reshape(-1, 3)
    # the gradient is the projection of a onto each face's plane
    e1, e2 = m.V[m.F[:, 1]] - m.V[m.F[:, 0]], m.V[m.F[:, 2]] - m.V[m.F[:, 0]]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    expected = a[None] - (n @ a)[:, None] * n
    np.testing.assert_allclose(g, expected, atol=1e-10)


def test_jacobians_of_identity_and_affine_maps():
    m = grid_mesh(4)
    J0 = jacobians(grad(m.V, m.F), m.V)
    P = np.diag([1.0, 1.0, 0.0])  # in-plane identity for a planar mesh
    np.testing.assert_allclose(J0, np.broadcast_to(P, J0.shape), atol=1e-12)
    A = np.array([[2.0, 0.5, 0.0], [-0.3, 1.5, 0.0], [0.1, 0.2, 0.0]])
    J = jacobians(grad(m.V, m.F), m.V @ A.T)
    np.testing.assert_allclose(J, np.broadcast_to(A @ P, J.shape), atol=1e-12)


def test_flatten_and_unflatten_jacobians_are_inverse_layouts():
    from apap_mi.geometry import flatten_jacobians, unflatten_jacobians

    m = sphere_mesh(1)
    G = grad(m.V, m.F)
    V = m.V + 0.1 * np.random.default_rng(0).normal(size=m.V.shape)
    J = jacobians(G, V)
    np.testing.assert_array_equal(unflatten_jacobians(flatten_jacobians(J)), J)
    np.testing.assert_array_equal(flatten_jacobians(J), G @ V)
    Jt = torch.as_tensor(J)
    assert torch.equal(unflatten_jacobians(flatten_jacobians(Jt)), Jt)


@pytest.mark.parametrize("make", [lambda: sphere_mesh(2), lambda: grid_mesh(8, jitter=0.3)], ids=["3d", "2d"])
def test_round_trip_returns_source(make):
    m = make()
    system = PoissonSystem(m.V, m.F, [0, 5])
    V = system.solve(system.J0).numpy()
    assert np.abs(V - m.V).max() < 1e-9


def test_planar_solve_stays_in_plane():
    m = grid_mesh(6, jitter=0.3)
    system = PoissonSystem(m.V, m.F, [0])
    assert system.planar
    J = system.J0 + 0.1 * torch.randn_like(system.J0, generator=torch.Generator().manual_seed(0))
    V = system.solve(J)
    assert torch.all(V[:, 2] == 0)


def test_matches_dense_least_squares():
    """Eqn. 3 solved densely: argmin ||L V - G^T M J||^2 + lambda ||K_a V - T_a||^2."""
    m = sphere_mesh(1)
    anchors = np.array([0, 3])
    lam = 0.7
    system = PoissonSystem(m.V, m.F, anchors, anchor_weight=lam)
    rng = np.random.default_rng(1)
    J = system.J0.numpy() + 0.2 * rng.normal(size=system.J0.shape)
    T_a = m.V[anchors] + 0.1 * rng.normal(size=(2, 3))
    V = system.solve(torch.as_tensor(J), torch.as_tensor(T_a)).numpy()

    G, M = system.G.toarray(), system.M.toarray()
    L = G.T @ M @ G
    K = np.zeros((2, len(m.V)))
    K[[0, 1], anchors] = 1
    A = np.vstack([L, np.sqrt(lam) * K])
    b = np.vstack([G.T @ M @ J.swapaxes(1, 2).reshape(-1, 3), np.sqrt(lam) * T_a])
    V_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.abs(V - V_ref).max() < 1e-8


def test_gradcheck_in_J_and_anchor_targets():
    m = sphere_mesh(0)
    system = PoissonSystem(m.V, m.F, [0, 4], anchor_weight=1.3)
    J = (system.J0 + 0.05 * torch.randn(system.J0.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
    T = (system.anchor_positions + 0.01).requires_grad_(True)
    W = torch.randn(len(m.V), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.autograd.gradcheck(lambda J, T: (system.solve(J, T) * W).sum(), (J, T))
    assert torch.autograd.gradcheck(lambda J, T: system.solve(J, T), (J, T))


def test_gradcheck_planar():
    m = grid_mesh(3, jitter=0.2)
    system = PoissonSystem(m.V, m.F, [0])
    J = system.J0.clone().requires_grad_(True)
    T = system.anchor_positions.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda J, T: system.solve(J, T), (J, T))


@pytest.mark.parametrize("make, anchors", [(lambda: sphere_mesh(1), [0, 4]), (lambda: grid_mesh(5, jitter=0.2), [0])])
def test_restricted_solve_is_the_full_solve_at_its_rows(make, anchors):
    """V*[K] from W = R^T A^{-1} K^T equals rows K of the full solve, and so do its gradients (in J and
    T_a, against autograd through the full solve and against finite differences)."""
    m = make()
    system = PoissonSystem(m.V, m.F, anchors, anchor_weight=1.3)
    ids = np.array([len(m.V) - 1, 7, 3])
    rs = system.restricted(ids)
    g = torch.Generator().manual_seed(0)
    J = (system.J0 + 0.05 * torch.randn(system.J0.shape, dtype=torch.float64, generator=g)).requires_grad_(True)
    T = (system.anchor_positions + 0.01).requires_grad_(True)
    W = torch.randn(len(ids), 3, dtype=torch.float64, generator=g)
    full = system.solve(J, T)[torch.as_tensor(ids)]
    part = rs.solve(J, T)
    assert torch.abs(part - full).max() < 1e-12
    gJ_full, gT_full = torch.autograd.grad((full * W).sum(), (J, T))
    gJ, gT = torch.autograd.grad((part * W).sum(), (J, T))
    assert torch.abs(gJ - gJ_full).max() < 1e-12 and torch.abs(gT - gT_full).max() < 1e-12
    assert torch.abs(gJ).max() > 1e-3  # not vacuous
    assert torch.autograd.gradcheck(lambda J, T: rs.solve(J, T), (J, T))
    # negative control: other rows are not these
    other = system.solve(J, T)[torch.as_tensor((ids + 1) % len(m.V))]
    assert torch.abs(part - other).max() > 1e-3


def test_restricted_solve_refuses_what_would_not_fit():
    m = sphere_mesh(1)
    system = PoissonSystem(m.V, m.F, [0])
    assert system.restricted([1, 2], max_bytes=3 * len(m.F) * 2 * 8) is not None
    assert system.restricted([1, 2], max_bytes=3 * len(m.F) * 2 * 8 - 1) is None
    with pytest.raises(ValueError, match="vertex indices"):
        system.restricted([len(m.V)])


@pytest.mark.parametrize("backend", ["scipy", "cholmod"])
def test_factor_backends_agree(backend):
    m = sphere_mesh(1)
    a = PoissonSystem(m.V, m.F, [0], backend="cholespy")
    b = PoissonSystem(m.V, m.F, [0], backend=backend)
    assert b.backend == backend
    J = a.J0 * 1.1 + 0.01 * torch.randn(a.J0.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(a.solve(J), b.solve(J), atol=1e-10)


def test_auto_factorises_with_cholmod_and_switches_to_cholespy_for_many_solves():
    m = sphere_mesh(1)
    s = PoissonSystem(m.V, m.F, [0])
    assert s.backend == "cholmod"
    J = s.J0 * 1.1 + 0.01 * torch.randn(s.J0.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    before = s.solve(J)
    s.switch_to_fast_solves()
    assert s.backend == "cholespy"
    assert torch.allclose(s.solve(J), before, atol=1e-10)
    named = PoissonSystem(m.V, m.F, [0], backend="cholmod")
    named.switch_to_fast_solves()  # a named backend is kept
    assert named.backend == "cholmod"
    with pytest.raises(ValueError, match="backend must be one of"):
        PoissonSystem(m.V, m.F, [0], backend="lu")


@pytest.mark.parametrize("release", [True, False], ids=["released", "negative-control"])
def test_script_exits_without_leak_reports(tmp_path, release):
    """A script whose globals keep an autograd graph of a solve (and so the native factor) exits quietly.

    Negative control: without the exit hook that frees the factors, nanobind reports the leak."""
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(
        "import atexit, torch\n"
        "from apap_mi.geometry import PoissonSystem\n"
        "from apap_mi.geometry import poisson\n"
        f"if not {release}:\n    atexit.unregister(poisson._release_native_factors)\n"
        "V0 = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]\n"
        "s = PoissonSystem(torch.tensor(V0, dtype=torch.float64).numpy(), [[0, 1, 2], [0, 2, 3]], [0, 1], backend='cholespy')\n"
        "J = s.J0.clone().requires_grad_(True)\n"
        "V = s.solve(J)\n"
        "assert poisson._CholespyFactor._live, 'the test needs the cholespy factor'\n"
    )
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert ("nanobind: leaked" in run.stderr) is not release, run.stderr


def test_anchor_targets_follow_the_callers_order():
    """Anchors given unsorted: targets are read in that order (a permuted call gives the same V*)."""
    m = grid_mesh(6)
    anchors = [30, 0, 17]
    T = torch.as_tensor(m.V[anchors] + [[0.1, 0.0, 0.0], [0.0, -0.05, 0.0], [0.0, 0.0, 0.0]])
    a = PoissonSystem(m.V, m.F, anchors)
    np.testing.assert_array_equal(a.anchor_positions.numpy(), m.V[anchors])
    perm = [2, 0, 1]
    b = PoissonSystem(m.V, m.F, [anchors[i] for i in perm])
    Va, Vb = a.solve(a.J0, T), b.solve(b.J0, T[perm])
    torch.testing.assert_close(Va, Vb, rtol=0, atol=1e-12)
    # negative control: the same targets in the other order are a different edit
    assert (a.solve(a.J0, T[perm]) - Va).abs().max() > 1e-3
    with pytest.raises(MeshError, match="listed twice"):
        PoissonSystem(m.V, m.F, [0, 30, 0])
