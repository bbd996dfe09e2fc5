"""The SecondStage's update rules: Large Steps' uniform Adam against Adam, analytically and in Alg. 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apap_mi.deform import DeformConfig, deform
from apap_mi.edit import Edit
from apap_mi.optim import UniformAdam, make_optimizer
from conftest import grid_mesh


def _steps(opt_cls, grads, **kw):
    """Positions after one step per gradient in ``grads``, starting at 0."""
    x = torch.zeros(len(grads[0]), dtype=torch.float64, requires_grad=True)
    opt = opt_cls([x], **kw)
    out = []
    for g in grads:
        x.grad = torch.as_tensor(g, dtype=torch.float64)
        opt.step()
        out.append(x.detach().clone())
    return out


def test_first_step_is_the_gradient_over_its_largest_entry():
    """Step 1: m_hat = g and v_hat = g^2, so the update is -lr g / max|g| (Adam's: -lr sign(g))."""
    g = np.array([2.0, -0.5, 0.1, 0.0])
    (x,) = _steps(UniformAdam, [g], lr=1e-2)
    np.testing.assert_allclose(x.numpy(), -1e-2 * g / 2.0, rtol=1e-6)
    (a,) = _steps(torch.optim.Adam, [g], lr=1e-2)  # negative control: Adam moves every nonzero entry by lr
    np.testing.assert_allclose(a.numpy(), -1e-2 * np.sign(g), rtol=1e-5)


def test_weakly_pushed_entries_move_proportionally_less():
    """A constant gradient [1, 0.1]: uniform Adam keeps the ratio 10 : 1 of the moves at every step, Adam
    moves both alike; the entry pushed hardest moves by lr per step in both."""
    grads = [[1.0, 0.1]] * 20
    x = _steps(UniformAdam, grads, lr=1e-3)[-1].numpy()
    a = _steps(torch.optim.Adam, grads, lr=1e-3)[-1].numpy()
    assert x[1] / x[0] == pytest.approx(0.1, rel=1e-6)
    assert a[1] / a[0] == pytest.approx(1.0, rel=1e-4)
    assert x[0] == pytest.approx(-20 * 1e-3, rel=1e-5) and a[0] == pytest.approx(-20 * 1e-3, rel=1e-5)


def test_one_entry_is_adam():
    """With a single entry the max is the entry itself: the same steps as Adam, for changing gradients."""
    grads = [[g] for g in np.random.default_rng(0).normal(size=15)]
    x = torch.stack(_steps(UniformAdam, grads, lr=3e-3)).numpy()
    a = torch.stack(_steps(torch.optim.Adam, grads, lr=3e-3)).numpy()
    np.testing.assert_allclose(x, a, rtol=1e-6, atol=1e-12)


def test_state_dict_round_trip_continues_exactly():
    """Three steps, a saved and reloaded state, two more: the same as five steps in a row."""
    grads = list(np.random.default_rng(1).normal(size=(5, 6)))
    full = _steps(UniformAdam, grads, lr=1e-2)[-1]
    x = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    opt = UniformAdam([x], lr=1e-2)
    for g in grads[:3]:
        x.grad = torch.as_tensor(g)
        opt.step()
    saved, x2 = opt.state_dict(), x.detach().clone().requires_grad_(True)
    opt2 = UniformAdam([x2], lr=1e-2)
    opt2.load_state_dict(saved)
    for g in grads[3:]:
        x2.grad = torch.as_tensor(g)
        opt2.step()
    assert torch.equal(x2.detach(), full)


def test_bad_settings_are_refused():
    x = torch.zeros(2, requires_grad=True)
    with pytest.raises(ValueError, match="unknown optimizer 'sgd'"):
        make_optimizer("sgd", [x], 1e-3)
    with pytest.raises(ValueError, match="lr must be positive"):
        UniformAdam([x], lr=0.0)


def test_second_stage_steps_with_the_chosen_rule():
    """One SecondStage step from J_0: the largest entry of the step is lr_second with either rule, but with
    uniform Adam most pushed entries move much less (Adam: about lr_second wherever there is a gradient)."""
    from apap_mi.geometry import PoissonSystem
    from test_deform import _tiny_prior

    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    lr = 5e-4
    steps = {}
    for rule in ("adam", "uniform_adam"):
        cfg = DeformConfig(stages="second", iters_second=1, lr_second=lr, lora=False, resolution=24, spp=1,
                           region_anchors=False, optimizer_second=rule, smooth_length=0.0, min_prior_gap=0.0,
                           sds_variant="sds")  # DDS would vanish at J_0, the source: SDS pushes every face
        r = deform(m, e, cfg, prior=_tiny_prior(), progress=False)
        steps[rule] = (r.J - PoissonSystem(m.V, m.F, e.anchor_ids).J0).abs().flatten()
    for rule, step in steps.items():
        assert float(step.max()) == pytest.approx(lr, rel=1e-4), rule
    pushed = steps["adam"] > 0  # entries with a gradient (a planar mesh's z entries have none)
    assert pushed.sum() > 20
    assert float(steps["adam"][pushed].median()) > 0.9 * lr
    assert float(steps["uniform_adam"][pushed].median()) < 0.5 * lr
