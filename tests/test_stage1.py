"""FirstStage (Alg. 1: L_h only) and the ARAP baseline."""

import numpy as np
import torch

from apap_mi.baselines import arap
from apap_mi.deform import DeformConfig, deform, handle_loss
from apap_mi.edit import Edit
from conftest import grid_mesh, sphere_mesh


def _edit(m, h, a, d):
    return Edit([h], m.V[[h]] + d, [a], m.V[[a]], region_radius=0.0)


def test_stage1_reduces_handle_loss_100x():
    m = sphere_mesh(2)
    h = int(np.argmax(m.V[:, 1]))
    a = int(np.argmin(m.V[:, 1]))
    e = _edit(m, h, a, [0.0, 0.15, 0.05])
    cfg = DeformConfig(prior="none", stages="first", iters_first=300)
    r = deform(m, e, cfg, progress=False)
    L = r.history["L_h"]
    assert len(L) == 300 and L[-1] < L[0] / 100
    assert r.handle_error_after < r.handle_error_before / 10
    # the result is what the final solve of the stored J gives, and anchors stay put
    assert np.linalg.norm(r.mesh.V[a] - m.V[a]) < 1e-3


def test_stage1_on_2d_mesh_stays_planar():
    m = grid_mesh(8, jitter=0.2)
    e = _edit(m, 80, 0, [0.1, 0.1, 0.0])
    r = deform(m, e, DeformConfig(prior="none", stages="first", iters_first=100), progress=False)
    assert np.all(r.mesh.V[:, 2] == 0)
    assert r.history["L_h"][-1] < r.history["L_h"][0]


def test_handle_loss_definition():
    V = torch.tensor([[0.0, 0, 0], [1, 1, 1], [2, 0, 0]])
    T = torch.tensor([[1.0, 1, 1], [2, 2, 0]])
    ids = torch.tensor([1, 2])
    assert torch.isclose(handle_loss(V, ids, T), torch.tensor((0.0 + 0 + 0 + 0 + 4 + 0) / 2))


def test_arap_meets_constraints():
    # 3D needs three anchors not on one line (two points leave a free rotation); 2D needs two points
    for m, h, a in ((sphere_mesh(2), 3, [40, 41, 60]), (grid_mesh(8), 80, [0])):
        d = [0.0, 0.2, 0.0]
        e = Edit([h], m.V[[h]] + d, a, m.V[a], region_radius=0.0)
        out = arap(m, e)
        np.testing.assert_allclose(out.V[h], m.V[h] + d, atol=1e-9)
        np.testing.assert_allclose(out.V[a], m.V[a], atol=1e-9)
        if m.is_planar:
            assert np.all(out.V[:, 2] == 0)
        assert np.isfinite(out.V).all()


def test_poisson_init_meets_handles_at_start_of_second_stage():
    import torch

    from apap_mi.deform import poisson_init, prepare_edit
    from apap_mi.geometry import PoissonSystem

    for m, h, a in ((sphere_mesh(2), 3, 40), (grid_mesh(8, jitter=0.2), 80, 0)):
        e = Edit([h], m.V[[h]] + [0.0, 0.15, 0.0], [a], m.V[[a]], region_radius=0.05)
        cfg = DeformConfig(prior="none").resolved(m, e)
        used = prepare_edit(m, e, cfg)
        system = PoissonSystem(m.V, m.F, used.anchor_ids)
        J = torch.as_tensor(poisson_init(m, used, system.G, system.M))
        V = system.solve(J, torch.as_tensor(used.anchor_targets)).numpy()
        np.testing.assert_allclose(V[used.handle_ids], used.handle_targets, atol=1e-8)
        np.testing.assert_allclose(V[used.anchor_ids], used.anchor_targets, atol=1e-8)


def test_first_stage_equals_a_plain_adam_loop_on_L_h():
    """--stages first is exactly M Adam steps on L_h(V*(J)) from J_0 (reference loop written here)."""
    import torch

    from apap_mi.geometry import PoissonSystem

    m = sphere_mesh(1)
    # A target off every axis: where a move along one axis leaves entries of dL_h/dJ zero but for
    # float rounding, Adam's normalised step turns that rounding into steps of up to lr, and two
    # equal-valued evaluation orders (the run's K_h V* = W^T vec(J), the full solve here) part ways.
    e = Edit([3], m.V[[3]] + [0.03, 0.1, -0.05], [20], m.V[[20]], region_radius=0.0)
    r = deform(m, e, DeformConfig(prior="none", stages="first", iters_first=25, region_anchors=False), progress=False)
    system = PoissonSystem(m.V, m.F, [20])
    J = system.J0.clone().requires_grad_(True)
    opt = torch.optim.Adam([J], lr=1e-3)
    T_h = torch.as_tensor(e.handle_targets)
    for _ in range(25):
        V = system.solve(J)
        loss = ((V[[3]] - T_h) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.allclose(r.J, J.detach(), atol=1e-12)
