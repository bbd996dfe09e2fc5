"""The SecondStage's trust region (apap_mi.trust): its premise (V* linear in J), the bisection against an
analytic answer, and the wiring in Alg. 1 (the prior's change is scaled back, the report says so)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from apap_mi.config import DeformConfig
from apap_mi.geometry.poisson import PoissonSystem
from apap_mi.trust import silhouette_iou, trust_region
from conftest import grid_mesh


def _strip(width: float, size: int = 200) -> np.ndarray:
    """A (1, 1, size) silhouette covering x < width of [0, 1]: IoU(a, b) = min/max of the widths."""
    x = (np.arange(size) + 0.5) / size
    return (x < width)[None, None, :]


def test_iou_identities():
    a = _strip(0.5)
    assert silhouette_iou(a, a) == 1.0
    assert silhouette_iou(a, _strip(0.25)) == pytest.approx(0.5, abs=0.01)
    assert silhouette_iou(np.zeros((2, 4, 4), bool), np.zeros((2, 4, 4), bool)) == 1.0  # empty views agree
    with pytest.raises(ValueError):
        silhouette_iou(a, np.zeros((1, 2, 2), bool))


def test_bisection_finds_the_analytic_alpha():
    # the "mesh" is one number, the strip's width: V_1 = 1.0, V_2 = 0.2; IoU(alpha) = (1 - 0.8 alpha) / 1
    V1, V2 = np.array([[1.0, 0, 0]]), np.array([[0.2, 0, 0]])
    calls = []

    def silhouettes(V):
        calls.append(float(V[0, 0]))
        return _strip(float(V[0, 0]))

    r = trust_region(V1, V2, silhouettes, min_iou=0.9, bisections=10)
    assert r.held_back and r.iou_unscaled == pytest.approx(0.2, abs=0.01)
    assert r.alpha == pytest.approx(0.1 / 0.8, abs=2 ** -10 + 0.01)  # 1 - 0.8 alpha = 0.9
    assert r.iou >= 0.9
    # inside the region: nothing is scaled back; threshold 0: no render at all
    assert trust_region(V1, V1 * 0.95, silhouettes, 0.9).alpha == 1.0
    calls.clear()
    assert trust_region(V1, V2, silhouettes, 0.0).alpha == 1.0 and not calls
    with pytest.raises(ValueError):
        trust_region(V1, V2, silhouettes, 1.5)


def test_poisson_solve_is_affine_in_J():
    """The premise of scaling back in J: V*(J_1 + alpha (J_2 - J_1)) = V_1 + alpha (V_2 - V_1)."""
    m = grid_mesh(6, jitter=0.2)
    s = PoissonSystem(m.V, m.F, np.array([0, 5]), planar=True)
    T_a = torch.as_tensor(m.V[[0, 5]] + 0.1, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    J1 = s.J0 + 0.1 * torch.randn(s.J0.shape, generator=g, dtype=torch.float64)
    J2 = s.J0 + 0.3 * torch.randn(s.J0.shape, generator=g, dtype=torch.float64)
    V1, V2 = s.solve(J1, T_a), s.solve(J2, T_a)
    for alpha in (0.0, 0.3, 1.0):
        assert torch.allclose(s.solve(J1 + alpha * (J2 - J1), T_a), V1 + alpha * (V2 - V1), atol=1e-10)


class _Prior:
    def __init__(self, knows: bool):
        self.knows_object = knows


def test_deform_scales_back_a_destroyed_shape():
    """Alg. 1's wiring: where the prior does not know the object, a SecondStage result that squashes the
    mesh to a third of its width is scaled back until its silhouette keeps IoU >= 0.9 with the L_h
    result; a threshold of 0, or a prior that knows the object, keeps it."""
    from apap_mi.deform import _State, apply_trust_region, build_problem
    from apap_mi.edit import Edit
    from apap_mi.render import Renderer

    m = grid_mesh(8)
    e = Edit([80], m.V[[80]] + [0, 0.05, 0], [0], m.V[[0]])
    config = DeformConfig(prior="tiny", trust_iou=0.9, resolution=48, spp=1).resolved(m, e)
    problem = build_problem(m, e, config)
    renderer = Renderer(problem.mesh, views="2d", resolution=48, spp=1)
    J1 = problem.system.J0.clone()
    squash = torch.diag(torch.tensor([0.3, 1.0, 1.0], dtype=torch.float64))
    state = _State(J=squash @ J1, stage=2, iteration=0, optimizer=None, J_first=J1)
    with pytest.warns(UserWarning, match="does not seem to know this shape"):
        trust, off, V = apply_trust_region(problem, config, state, renderer, _Prior(knows=False))
    assert off is None and trust.held_back and 0.0 < trust.alpha < 1.0
    assert trust.iou_unscaled < 0.9 <= trust.iou
    assert torch.allclose(state.J, J1 + trust.alpha * (squash @ J1 - J1))
    # the V it returns (V_1 + alpha (V_2 - V_1), no further solve) is the solve of the scaled-back J
    np.testing.assert_allclose(V, problem.system.solve(state.J, problem.T_a).cpu().numpy(), atol=1e-9)
    # negative controls: the check off, or a prior that knows the object, keep the squashed result
    state = _State(J=squash @ J1, stage=2, iteration=0, optimizer=None, J_first=J1)
    assert apply_trust_region(problem, dataclasses.replace(config, trust_iou=0.0), state, renderer,
                              _Prior(knows=False)) == (None, None, None)
    trust, off, V = apply_trust_region(problem, config, state, renderer, _Prior(knows=True))
    assert trust is None and V is None and "knows" in off
    assert torch.equal(state.J, squash @ J1)


@pytest.mark.slow
def test_cli_skips_or_holds_back_an_object_the_prior_does_not_know(tmp_path):
    """As a user types it: a mesh named 'mesh' is no category of the embedded prior. By default the
    SecondStage is skipped, said in a warning and in report.json, and the result is the L_h one
    (the same vertices as --stages first); with --no-skip-unknown it runs, held back by the trust region."""
    import subprocess
    import sys

    from apap_mi.edit import write_edit_json
    from apap_mi.geometry import load_mesh, save_obj

    m = grid_mesh(6)
    save_obj(m, tmp_path / "mesh.obj")
    write_edit_json(Edit_for(m), m, tmp_path / "edit.json")
    base = [sys.executable, "-m", "apap_mi.cli", "deform", str(tmp_path / "mesh.obj"), "--edit", str(tmp_path / "edit.json"),
            "--iters-first", "5", "--iters-second", "5", "--lora-steps", "0", "--resolution", "32", "--spp", "1"]

    def run(*flags, out):
        r = subprocess.run(base + [*flags, "--out", str(tmp_path / out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return r, json.loads((tmp_path / out / "report.json").read_text())

    r, report = run(out="default")
    safeguards = report["safeguards"]
    assert "SecondStage was skipped" in r.stderr and safeguards["skipped_second_stage"]
    assert "no model of" in safeguards["skip_reason"] and safeguards["gate"] is None and safeguards["trust_region"] is None
    assert report["iterations"] == {"first": 5, "second": 0}
    _, first = run("--stages", "first", out="first")
    assert np.allclose(load_mesh(tmp_path / "default" / "deformed.obj").V, load_mesh(tmp_path / "first" / "deformed.obj").V)

    _, held = run("--no-skip-unknown", "--trust-iou", "0.95", out="held")
    assert held["safeguards"]["skip_reason"] is None and not held["safeguards"]["skipped_second_stage"]
    trust = held["safeguards"]["trust_region"]
    assert held["iterations"]["second"] == 5 and trust["min_iou"] == 0.95
    assert 0.0 <= trust["alpha"] <= 1.0 and (trust["iou"] >= 0.95 or not trust["held_back"])
    bad = subprocess.run(base + ["--trust-iou", "1.5", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "--trust-iou must lie in [0, 1]" in bad.stderr


def test_the_preset_skip_applies_where_an_L_h_result_exists_and_says_why():
    """``skip_second_stage`` (the embedded prior's 3D preset) turns the SecondStage off with a warning and a
    reason, whatever the object; not with --stages second (no L_h result to fall back on) or first (nothing
    to skip); the reason for an unknown object is a different one."""
    from apap_mi.deform import skipped_second_stage

    config = DeformConfig(prior="tiny", skip_second_stage=True, skip_unknown=True, dim="3d", preset="embedded",
                          object_name="table")
    with pytest.warns(UserWarning, match="runs no SecondStage in 3D"):
        off, reason = skipped_second_stage(config, _Prior(knows=True))
    assert off.stages == "first" and "validation" in reason and "--no-skip-second-stage" in reason
    for stages in ("second", "first"):
        kept, none = skipped_second_stage(dataclasses.replace(config, stages=stages), _Prior(knows=True))
        assert none is None and kept.stages == stages
    kept, none = skipped_second_stage(dataclasses.replace(config, skip_second_stage=False), _Prior(knows=True))
    assert none is None and kept.stages == "both"
    with pytest.warns(UserWarning, match="no model of"):  # negative control: the other safeguard's reason
        _, reason = skipped_second_stage(dataclasses.replace(config, skip_second_stage=False), _Prior(knows=False))
    assert "validation" not in reason
    with pytest.warns(UserWarning, match="as asked"):  # forced where the preset runs it: no validation cited
        off, reason = skipped_second_stage(dataclasses.replace(config, dim="2d"), _Prior(knows=True))
    assert off.stages == "first" and "validation" not in reason and "--skip-second-stage" in reason


def test_cli_3d_defaults_as_a_user_types_it(tmp_path):
    """As a user types it, on a 3D mesh of a category the priors know. The default prior's 3D row runs the SecondStage
    with the ground contact and the source's mirror planes and no SDS (w_sds 0), and says so in report.json.
    The embedded DDPM's 3D row says why it runs no SecondStage, records it, and
    --no-skip-second-stage runs it."""
    import subprocess
    import sys

    from apap_mi.edit import Edit, write_edit_json
    from apap_mi.geometry import save_obj
    from conftest import sphere_mesh

    m = sphere_mesh(1)  # an ellipsoid: mirror symmetric in x and z
    save_obj(m, tmp_path / "mesh.obj")
    top, bottom = int(np.argmax(m.V[:, 1])), int(np.argmin(m.V[:, 1]))
    write_edit_json(Edit([top], m.V[[top]] + [0, 0.1, 0], [bottom], m.V[[bottom]]), m, tmp_path / "edit.json")
    base = [sys.executable, "-m", "apap_mi.cli", "deform", str(tmp_path / "mesh.obj"), "--edit",
            str(tmp_path / "edit.json"), "--object", "vase", "--iters-first", "5", "--iters-second", "3",
            "--lora-steps", "0", "--resolution", "32", "--spp", "1", "--frame-every", "0", "--picture-resolution", "32"]

    def run(*flags, out):
        r = subprocess.run(base + [*flags, "--out", str(tmp_path / out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return r, json.loads((tmp_path / out / "report.json").read_text())

    r, report = run(out="default")
    assert "runs no SecondStage" not in r.stderr and report["safeguards"]["skip_reason"] is None
    assert report["iterations"] == {"first": 5, "second": 3}
    assert (report["config"]["w_sds"], report["config"]["w_contact"], report["config"]["w_symmetry"]) == (0.0, 1.0, 10.0)
    assert report["edit"]["mirror_planes"] == ["x", "z"]
    r, tiny = run("--prior", "tiny", out="tiny")
    assert "runs no SecondStage in 3D" in r.stderr and "--no-skip-second-stage" in r.stderr
    assert tiny["safeguards"]["skipped_second_stage"] and "validation" in tiny["safeguards"]["skip_reason"]
    assert tiny["iterations"] == {"first": 5, "second": 0}
    r, asked = run("--prior", "tiny", "--no-skip-second-stage", out="asked")
    assert "runs no SecondStage" not in r.stderr and asked["safeguards"]["skip_reason"] is None
    assert asked["iterations"] == {"first": 5, "second": 3}
    assert asked["config"]["optimizer_second"] == "uniform_adam"  # the 3D row's rule where it is asked for


def Edit_for(m):
    from apap_mi.edit import Edit

    return Edit([len(m.V) - 1], m.V[[-1]] + [0, 0.05, 0], [0], m.V[[0]])


# ----------------------------------------------------------------------------------------------
# The gate: no SecondStage where the prior finds the L_h result as plausible as the source


def test_prior_gate_is_the_relative_gap_of_the_errors():
    from apap_mi.trust import prior_gate

    g = prior_gate(0.020, 0.023, 0.1)
    assert g.gap == pytest.approx(0.15) and g.runs_second_stage
    assert not prior_gate(0.020, 0.021, 0.1).runs_second_stage  # +5%: nothing to correct
    assert not prior_gate(0.030, 0.020, 0.1).runs_second_stage  # the L_h result looks better than the source
    assert prior_gate(0.020, 0.020, 0.0).runs_second_stage  # threshold 0: always
    for bad in ((0.0, 0.1, 0.1), (float("nan"), 0.1, 0.1), (0.1, 0.1, -0.5)):
        with pytest.raises(ValueError):
            prior_gate(*bad)


def test_denoising_error_ranks_a_family_render_above_its_scrambled_pixels():
    """The shipped prior's denoising error: the same for the same generator state (common random numbers),
    lower for a render of a table than for the same pixels shuffled (measured on the shipped weights)."""
    from apap_mi.prior.tiny import TinyPrior
    from apap_mi.render import Renderer
    from apap_mi.synth import family

    mesh = family("table").build(family("table").sample(5), remesh=False)
    image = Renderer(mesh, views="2d", resolution=96, spp=2)(torch.as_tensor(mesh.V, dtype=torch.float32),
                                                              background=(0.5, 0.6, 0.7), need_mask=False)[0]
    image = image.permute(2, 0, 1)[None]
    shuffled = image.flatten(2)[..., torch.randperm(96 * 96, generator=torch.Generator().manual_seed(0))].view_as(image)
    prior = TinyPrior(category="table")
    error = lambda x: float(prior.denoising_error(x, generator=torch.Generator().manual_seed(0)))  # noqa: E731
    assert error(image) == error(image)
    assert error(image) < 0.8 * error(shuffled)


def test_denoising_error_ignores_the_instance_adapter():
    """The gate asks the family model, not the source's adapter: a LoRA whose B is not zero changes the
    UNet's prediction (negative control) but not the denoising error."""
    from apap_mi.prior import lora as lora_lib
    from test_deform import _tiny_prior

    prior = _tiny_prior()
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    before = float(prior.denoising_error(x, generator=torch.Generator().manual_seed(0)))
    lora_lib.inject_lora(prior.unet, rank=2, target_modules=prior.lora.target_modules, generator=torch.Generator().manual_seed(0))
    for p in lora_lib.lora_parameters(prior.unet):
        p.data.normal_(0, 0.5, generator=torch.Generator().manual_seed(2))
    t, labels = torch.tensor([100, 100]), torch.tensor([0, 0])
    with torch.no_grad():
        adapted = prior.unet(x, t, class_labels=labels).sample
        with lora_lib.adapters_disabled(prior.unet):
            plain = prior.unet(x, t, class_labels=labels).sample
    assert not torch.allclose(adapted, plain)
    assert float(prior.denoising_error(x, generator=torch.Generator().manual_seed(0))) == pytest.approx(before, rel=1e-6)
    with torch.no_grad():  # the adapter is back on afterwards
        assert torch.equal(prior.unet(x, t, class_labels=labels).sample, adapted)


@pytest.mark.parametrize("errors, runs", [((1.0, 1.0), False), ((1.0, 1.5), True)])
def test_deform_skips_the_second_stage_where_the_gate_finds_nothing_to_correct(errors, runs):
    """Alg. 1's wiring: the gate scores the source, then the L_h result; a gap under min_prior_gap skips the
    SecondStage with a warning (the result is the L_h one, the report says why), a larger one runs it."""
    import warnings

    from apap_mi.deform import deform
    from apap_mi.edit import Edit
    from test_deform import _tiny_prior

    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    prior = _tiny_prior()
    calls = []

    def denoising_error(images, timesteps=24, generator=None, adapted=False):
        assert not adapted  # the gate judges by the family, without the instance adapter
        calls.append(images.shape)
        return torch.tensor(errors[len(calls) - 1])

    prior.denoising_error = denoising_error
    cfg = DeformConfig(iters_first=5, iters_second=4, lora=False, resolution=24, spp=1, min_prior_gap=0.1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = deform(m, e, cfg, prior=prior, progress=False)
    assert len(calls) == 2 and calls[0][0] == 4  # one view of the 2D rig over 4 backgrounds
    assert r.history["stage"].count(2) == (4 if runs else 0)
    skipped = any("SecondStage was skipped" in str(w.message) for w in caught)
    assert skipped != runs
    gate = r.safeguards.gate
    assert gate.gap == pytest.approx(errors[1] / errors[0] - 1) and gate.runs_second_stage == runs
    assert r.safeguards.skipped_second_stage != runs and r.safeguards.skip_reason is None
    # the trust region acts only on objects the prior does not know, and is not consulted after a skip
    assert r.safeguards.trust_region is None
    assert r.safeguards.trust_region_off == ("the prior knows 'grid'" if runs else None)
    from apap_mi.commands.deform import gate_line

    line = gate_line(r.safeguards)  # the CLI says the gate's number where it let the stage run (a skip warns)
    assert (line is not None) == runs
    if runs:
        assert f"{gate.gap:+.1%}" in line and "--min-prior-gap 0.1" in line


def test_the_gate_leaves_a_second_stage_asked_for_on_its_own():
    """--stages second has no L_h result to judge (J_first is the source's J, as plausible as the source):
    the gate must not skip the only stage the user asked for, which would return the mesh undeformed."""
    from apap_mi.deform import deform
    from apap_mi.edit import Edit
    from test_deform import _tiny_prior

    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    prior = _tiny_prior()
    prior.denoising_error = lambda images, timesteps=24, generator=None: torch.tensor(1.0)  # a gap of 0
    cfg = DeformConfig(stages="second", iters_second=4, lora=False, resolution=24, spp=1, min_prior_gap=0.1)
    r = deform(m, e, cfg, prior=prior, progress=False)
    assert r.history["stage"].count(2) == 4 and r.safeguards.gate is None and not r.safeguards.skipped_second_stage
    assert r.handle_error_after < r.handle_error_before
    # the negative control: with a FirstStage the same zero gap skips the SecondStage
    both = deform(m, e, dataclasses.replace(cfg, stages="both", iters_first=3), prior=prior, progress=False)
    assert both.history["stage"].count(2) == 0 and both.safeguards.gate.gap == 0.0


def test_a_run_resumed_within_the_second_stage_reports_its_gate(tmp_path):
    """The gate decides at the SecondStage's first iteration; a run stopped after it and resumed scores it
    again for the report (the same numbers), and the resumed result is the uninterrupted one."""
    from apap_mi.deform import StopRequested, deform
    from apap_mi.edit import Edit
    from test_deform import _tiny_prior

    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    cfg = DeformConfig(iters_first=4, iters_second=4, lora=False, resolution=24, spp=1, min_prior_gap=1e-6,
                       checkpoint_every=1, frame_every=0, picture_resolution=32)

    def gated_prior():
        prior = _tiny_prior()
        errors = iter([0.01, 0.02] * 2)  # +100%: the SecondStage runs
        prior.denoising_error = lambda images, timesteps=24, generator=None: torch.tensor(next(errors))
        return prior

    full = deform(m, e, cfg, prior=gated_prior(), progress=False)
    with pytest.raises(StopRequested):
        deform(m, e, cfg, out_dir=tmp_path / "run", prior=gated_prior(), progress=False,
               on_iteration=lambda s, i, V: s == 2 and i == 2)
    r = deform(m, e, cfg, out_dir=tmp_path / "run", resume=True, prior=gated_prior(), progress=False)
    assert r.history["stage"].count(2) == 4
    np.testing.assert_allclose(r.history["L_sds"], full.history["L_sds"], rtol=1e-5)
    assert r.safeguards.gate.gap == pytest.approx(1.0) and not r.safeguards.skipped_second_stage


def test_a_gate_on_a_prior_that_cannot_score_is_refused_before_anything_runs():
    from apap_mi.deform import DeformError, configured_prior
    from apap_mi.prior.base import NoPrior

    with pytest.raises(DeformError, match="--min-prior-gap 0"):
        configured_prior(DeformConfig(prior="tiny", min_prior_gap=0.1), prior=NoPrior())
    assert configured_prior(DeformConfig(prior="tiny", min_prior_gap=0.0), prior=NoPrior()) is not None
