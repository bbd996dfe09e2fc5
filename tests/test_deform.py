"""Alg. 1 end to end in reduced configurations: every prior, outputs, stage logic, resume, failures."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from apap_mi.cli import main as cli
from apap_mi.deform import DeformConfig, DeformError, deform
from apap_mi.edit import Edit, EditError, write_edit_json
from apap_mi.geometry import load_mesh, save_obj
from conftest import grid_mesh, sphere_mesh

EXPECTED = ("deformed.obj", "deformed.mtl", "deformed_texture.png", "report.json", "summary.png", "optim.gif", "loss.png", "state.pt")


def _tiny_prior(category="object"):
    from apap_mi.prior.tiny import TinyPrior, TinyPriorConfig

    cfg = TinyPriorConfig(categories=(category,), image_size=16, block_out_channels=(8, 16), norm_num_groups=4,
                          attention_head_dim=8)
    return TinyPrior.from_config(cfg, seed=0, category=category)


@pytest.fixture
def inputs(tmp_path):
    m = grid_mesh(8, jitter=0.2)
    save_obj(m, tmp_path / "mesh.obj")
    h, a = 76, 4  # a top corner region and a bottom vertex
    e = Edit([h], m.V[[h]] + [0.0, 0.12, 0.0], [a], m.V[[a]])
    write_edit_json(e, m, tmp_path / "edit.json")
    return m, e, tmp_path


def _check_report(out, first, second, prior):
    for name in EXPECTED:
        assert (out / name).is_file(), name
    r = json.loads((out / "report.json").read_text())
    assert r["status"] == "complete" and r["prior"] == prior
    assert r["iterations"] == {"first": first, "second": second}
    assert r["mesh"]["vertices"] == 81 and r["mesh"]["faces"] == 128
    assert r["handle_error_after"] < r["handle_error_before"]
    assert set(r["seconds"]) == ({"stage1"} if first else set()) | ({"stage2"} if second else set())
    for stage in r["seconds"].values():
        assert stage["total"] >= sum(v for k, v in stage.items() if k != "total") * 0.999
    return r


def test_cli_prior_none(inputs):
    m, e, d = inputs
    out = d / "run"
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}
    assert cli(["deform", str(d / "mesh.obj"), "--edit", str(d / "edit.json"), "--prior", "none", "--iters-first", "40",
                "--resolution", "32", "--spp", "1", "--frame-every", "10", "--out", str(out)]) == 0
    r = _check_report(out, 40, 0, "none")
    assert r["config"]["region_handles"] is True  # 2D: region handles (paper)
    # written back in the input's units: reloading gives the input's frame
    from apap_mi.geometry import load_mesh

    back = load_mesh(out / "deformed.obj", normalise=False)
    assert np.abs(back.V[e.anchor_ids] - m.normalization.to_input(m.V[e.anchor_ids])).max() < 1e-3
    assert {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()} == before  # inputs untouched


def test_api_embedded_prior_with_lora_cache(inputs):
    m, e, d = inputs
    cfg = DeformConfig(iters_first=4, iters_second=4, lora_steps=2, resolution=32, spp=1, frame_every=2, picture_resolution=32,
                       preset="paper")  # the prior's own SDS settings, as the paper runs them
    r = deform(m, e, cfg, out_dir=d / "tiny", prior=_tiny_prior(), progress=False)
    rep = _check_report(d / "tiny", 4, 4, "tiny")
    assert rep["lora"]["status"] == "trained" and (d / "tiny" / "lora").is_dir()
    assert rep["sds"] == dataclasses.asdict(_tiny_prior().sds)  # the settings SDS ran with
    # second stage actually evaluated SDS (non-zero) and stayed finite
    L_sds = np.asarray(r.history["L_sds"])[np.asarray(r.history["stage"]) == 2]
    assert np.all(np.isfinite(L_sds)) and np.any(L_sds != 0)
    deform(m, e, cfg, out_dir=d / "tiny", prior=_tiny_prior(), progress=False)
    assert json.loads((d / "tiny" / "report.json").read_text())["lora"]["status"] == "loaded from cache"


def test_cli_stable_diffusion_tiny_model(inputs, tmp_path_factory):
    from experiments.tiny_sd import save_pipeline

    m, e, d = inputs
    model = save_pipeline(tmp_path_factory.mktemp("sd") / "tiny-sd")
    out = d / "sd"
    assert cli(["deform", str(d / "mesh.obj"), "--edit", str(d / "edit.json"), "--prior", "sd", "--model", str(model),
                "--iters-first", "3", "--iters-second", "3", "--lora-steps", "2", "--resolution", "32", "--spp", "1",
                "--frame-every", "2", "--picture-resolution", "32", "--object", "square", "--out", str(out)]) == 0
    r = _check_report(out, 3, 3, "sd")
    assert r["lora"]["status"] == "trained"
    meta = json.loads((out / "lora" / "metadata.json").read_text())
    assert meta["object_name"] == "square"


def test_second_stage_gradient_reaches_J_and_L_h_stays_bounded():
    m = grid_mesh(8, jitter=0.2)
    e = Edit([76], m.V[[76]] + [0.0, 0.12, 0.0], [4], m.V[[4]])
    prior = _tiny_prior()
    from apap_mi.deform import _make_sds_term, _Timer, prepare_edit
    from apap_mi.geometry import PoissonSystem
    from apap_mi.render import Renderer

    cfg = DeformConfig(resolution=32, spp=2, sds_variant="sds").resolved(m, e)  # DDS vanishes at the source's J_0
    used = prepare_edit(m, e, cfg)
    system = PoissonSystem(m.V, m.F, used.anchor_ids)
    term = _make_sds_term(Renderer(m, views="2d", resolution=32, spp=2), prior, cfg)
    J = system.J0.clone().requires_grad_(True)
    L = term(system.solve(J), 0, torch.Generator().manual_seed(0), _Timer())
    L.backward()
    assert torch.isfinite(J.grad).all() and J.grad.abs().max() > 0
    r = deform(m, e, DeformConfig(iters_first=30, iters_second=30, lora=False, resolution=32, spp=1, min_prior_gap=0.0),
               prior=prior, progress=False)  # the gate off: this is about the SecondStage itself
    h = np.asarray(r.history["L_h"])
    assert h[30:].max() < 10 * h[0]


def test_dds_term_is_zero_at_the_source_and_scores_against_its_render():
    """sds_variant 'dds': the SecondStage's term renders the source from the same view, background and
    samples as the deforming mesh and hands it to the prior as the reference; at the source itself the
    gradient on J vanishes (up to the solve's rounding), where plain SDS pulls (negative control); a
    moved mesh gets a gradient."""
    from apap_mi.deform import _make_sds_term, _Timer, prepare_edit
    from apap_mi.geometry import PoissonSystem
    from apap_mi.render import Renderer

    m = grid_mesh(8, jitter=0.2)
    e = Edit([76], m.V[[76]] + [0.0, 0.12, 0.0], [4], m.V[[4]])
    prior = _tiny_prior()
    cfg = DeformConfig(resolution=32, spp=2, sds_variant="dds").resolved(m, e)
    system = PoissonSystem(m.V, m.F, prepare_edit(m, e, cfg).anchor_ids)
    renderer = Renderer(m, views="2d", resolution=32, spp=2)

    def grad_J(config, J0, V_source=m.V):
        J = J0.clone().requires_grad_(True)
        term = _make_sds_term(renderer, prior, config, V_source)
        term(system.solve(J), 0, torch.Generator().manual_seed(0), _Timer()).backward()
        return J.grad

    plain = grad_J(dataclasses.replace(cfg, sds_variant="sds"), system.J0)
    at_source = grad_J(cfg, system.J0)
    moved = system.J0 + 0.05 * torch.randn(system.J0.shape, generator=torch.Generator().manual_seed(1), dtype=system.J0.dtype)
    away = grad_J(cfg, moved)
    assert plain.abs().max() > 0 and away.abs().max() > 0
    assert at_source.abs().max() <= 1e-3 * away.abs().max()
    with pytest.raises(ValueError, match="source's vertices"):
        _make_sds_term(renderer, prior, cfg, None)


def test_cli_sds_variant_as_a_user_types_it(tmp_path):
    """`apap-mi deform ... --sds-variant dds` runs the SecondStage with the delta denoising score and says so
    in report.json; with --no-trace-prior (the prior's modules, not its traced graph) the mesh is the same
    to the last digit; an unknown variant is refused with the choices."""
    import subprocess
    import sys

    m = grid_mesh(6)
    save_obj(m, tmp_path / "mesh.obj")
    write_edit_json(Edit([40], m.V[[40]] + [0.0, 0.08, 0.0], [3], m.V[[3]]), m, tmp_path / "edit.json")
    base = [sys.executable, "-m", "apap_mi.cli", "deform", str(tmp_path / "mesh.obj"), "--edit", str(tmp_path / "edit.json"),
            "--object", "table", "--prior", "tiny", "--iters-first", "5", "--iters-second", "3", "--lora-steps", "0",
            "--min-prior-gap", "0", "--resolution", "32", "--spp", "1", "--frame-every", "0", "--picture-resolution", "32"]
    r = subprocess.run(base + ["--sds-variant", "dds", "--deterministic", "--out", str(tmp_path / "dds")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "dds" / "report.json").read_text())
    assert report["config"]["sds_variant"] == "dds" and report["iterations"] == {"first": 5, "second": 3}
    assert report["config"]["trace_prior"] is True
    # --no-trace-prior: the prior's modules instead of its traced graph, and the same mesh to the last digit
    r = subprocess.run(base + ["--sds-variant", "dds", "--deterministic", "--no-trace-prior", "--out",
                               str(tmp_path / "eager")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "eager" / "report.json").read_text())["config"]["trace_prior"] is False
    traced, eager = (load_mesh(tmp_path / name / "deformed.obj", normalise=False).V for name in ("dds", "eager"))
    assert np.array_equal(traced, eager)
    r = subprocess.run(base + ["--sds-variant", "ism", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert r.returncode != 0 and "sds" in r.stderr and "dds" in r.stderr and "Traceback" not in r.stderr
    # --sds-denoise-steps: DDS against the prior's 2-step denoising, recorded; 0 is refused with one line
    r = subprocess.run(base + ["--sds-variant", "dds", "--sds-denoise-steps", "2", "--out", str(tmp_path / "k2")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "k2" / "report.json").read_text())["config"]["sds_denoise_steps"] == 2
    r = subprocess.run(base + ["--sds-denoise-steps", "0", "--out", str(tmp_path / "k0")], capture_output=True, text=True)
    assert r.returncode != 0 and "--sds-denoise-steps must be at least 1" in r.stderr and "Traceback" not in r.stderr


def test_the_second_stage_alone_runs_in_the_priors_fixed_weights_block(inputs):
    """deform enters the prior's fixed_weights() once, around the stages, where a SecondStage runs and
    trace_prior is on; the LoRA is trained before it (training inside it is refused), and with
    trace_prior off, or with the FirstStage alone, it is not entered. The traced run ends where the
    eager one does, bitwise (deterministic renders)."""
    m, e, _ = inputs
    cfg = DeformConfig(iters_first=4, iters_second=4, lora_steps=2, resolution=32, spp=1, frame_every=0,
                       picture_resolution=32, deterministic=True, min_prior_gap=0.0)
    entered = []

    def run(config):
        prior = _tiny_prior()
        real = prior.fixed_weights

        def counting():
            entered.append(config)
            return real()

        prior.fixed_weights = counting
        return deform(m, e, config, prior=prior, progress=False)

    traced = run(cfg)
    assert entered == [cfg]
    eager = run(dataclasses.replace(cfg, trace_prior=False))
    run(dataclasses.replace(cfg, stages="first"))
    assert len(entered) == 1
    assert torch.equal(traced.J, eager.J) and max(abs(v) for v in traced.history["L_sds"]) > 0


def test_lora_scope_sets_the_adapted_layers_on_a_copy_of_the_prior_and_keys_its_cache(tmp_path):
    """--lora-scope attention+resnets trains the instance LoRA on the ResNet convolutions too, on a copy of the
    prior (the caller's keeps the attention projections); the adapter cache is keyed by the scope, so an
    attention-only adapter is not reused for it (and is still reused for an attention-only run)."""
    from apap_mi.deform import configured_prior
    from apap_mi.prior.lora import LORA_TARGETS, SCOPE_TARGETS

    m = grid_mesh(4)
    e = Edit([20], m.V[[20]] + [0.0, 0.05, 0.0], [0], m.V[[0]])
    prior = _tiny_prior()
    cfg = DeformConfig(resolution=16, iters_first=2, iters_second=1, lora_steps=1, min_prior_gap=0.0,
                       frame_every=0)
    wide = configured_prior(dataclasses.replace(cfg, lora_scope="attention+resnets").resolved(m, e), prior)
    plain = configured_prior(cfg.resolved(m, e), prior)
    assert cfg.resolved(m, e).lora_scope == "attention"  # the paper's, in every preset row
    assert wide is not prior and wide.lora.target_modules == SCOPE_TARGETS["attention+resnets"]
    assert prior.lora.target_modules == LORA_TARGETS and plain.lora.target_modules == LORA_TARGETS

    out = tmp_path / "run"
    statuses = []
    for scope in ("attention", "attention", "attention+resnets"):
        deform(m, e, dataclasses.replace(cfg, lora_scope=scope), out_dir=out, prior=_tiny_prior(), progress=False)
        statuses.append(json.loads((out / "report.json").read_text())["lora"]["status"])
    assert statuses == ["trained", "loaded from cache", "trained"]


def test_guidance_scale_reaches_the_sds_step_on_a_copy_of_the_prior():
    """--sds-guidance-scale sets s of the SDS step's CFG on a copy of the prior (the caller's keeps its own):
    the copy's SDS settings are those the run has without the flag with s replaced, and its SDS gradient
    differs from theirs (the negative control)."""
    from apap_mi.deform import configured_prior

    m = grid_mesh(4)
    e = Edit([20], m.V[[20]] + [0.0, 0.05, 0.0], [0], m.V[[0]])
    prior = _tiny_prior()
    own = prior.sds.guidance_scale
    cfg = DeformConfig(resolution=16)
    used = configured_prior(dataclasses.replace(cfg, sds_guidance_scale=own + 7.0).resolved(m, e), prior)
    plain = configured_prior(cfg.resolved(m, e), prior)
    assert used is not prior and prior.sds.guidance_scale == own and plain.sds.guidance_scale == own
    assert used.sds == dataclasses.replace(plain.sds, guidance_scale=own + 7.0)
    image = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))

    def grad(p):
        x = image.clone().requires_grad_(True)
        p.sds_loss(x, generator=torch.Generator().manual_seed(1)).backward()
        return x.grad

    assert (grad(used) - grad(plain)).abs().max() > 1e-6


def test_dds_needs_a_prior_that_takes_a_reference():
    from apap_mi.prior.base import NoPrior

    class NoReference(NoPrior):
        name = "plain"
        supports_reference = False

    m = grid_mesh(4)
    e = Edit([20], m.V[[20]] + [0.0, 0.05, 0.0], [0], m.V[[0]])
    with pytest.raises(DeformError, match="--sds-variant dds"):
        deform(m, e, DeformConfig(sds_variant="dds", sds_draws=1, iters_first=1, iters_second=1, lora=False, resolution=16),
               prior=NoReference(), progress=False)


def test_denoise_steps_need_a_prior_that_takes_them():
    """--sds-denoise-steps k > 1 with a prior that scores against its one-step prediction only (the SD prior) is
    refused before any work, naming the flag; k = 1 is the paper's SDS and runs with any prior."""
    from apap_mi.prior.base import NoPrior

    m = grid_mesh(4)
    e = Edit([20], m.V[[20]] + [0.0, 0.05, 0.0], [0], m.V[[0]])
    cfg = dict(iters_first=1, iters_second=1, lora=False, resolution=16, min_prior_gap=0.0)
    with pytest.raises(DeformError, match="--sds-denoise-steps 3"):
        deform(m, e, DeformConfig(sds_denoise_steps=3, **cfg), prior=NoPrior(), progress=False)
    deform(m, e, DeformConfig(sds_denoise_steps=1, **cfg), prior=NoPrior(), progress=False)


@pytest.mark.parametrize("stages, lr, lr_second, expected", [
    ("first", 2e-3, 5e-4, 2e-3),   # FirstStage steps with lr
    ("second", 2e-3, 5e-4, 5e-4),  # SecondStage with lr_second when given
    ("second", 2e-3, None, 2e-3),  # ... and with lr otherwise
])
def test_each_stage_steps_with_its_learning_rate(stages, lr, lr_second, expected):
    """Adam's first step is lr * g / (|g| + eps) per entry: at most lr, and lr itself where |g| >> eps."""
    from apap_mi.geometry import PoissonSystem

    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    cfg = DeformConfig(stages=stages, iters_first=1, iters_second=1, lr=lr, lr_second=lr_second, lora=False,
                       resolution=24, spp=1, region_anchors=False, preset="paper")  # paper: lr_second None -> lr
    r = deform(m, e, cfg, prior=_tiny_prior(), progress=False)
    step = (r.J - PoissonSystem(m.V, m.F, e.anchor_ids).J0).abs()
    assert float(step.max()) <= expected * (1 + 1e-9)
    np.testing.assert_allclose(float(step.max()), expected, rtol=1e-4)
    assert float(step[step > 0.5 * expected].median()) == pytest.approx(expected, rel=1e-3)


def test_bad_learning_rates_are_refused():
    m = grid_mesh(4)
    e = Edit([20], m.V[[20]] + [0.0, 0.1, 0.0], [0], m.V[[0]])
    for bad in (dict(lr=0.0), dict(lr_second=-1e-3), dict(lr_second=float("nan"))):
        with pytest.raises(ValueError, match="must be a positive number"):
            DeformConfig(prior="none", **bad).resolved(m, e)


def test_sds_t_max_caps_the_sampled_timesteps(monkeypatch, tmp_path):
    import apap_mi.prior.tiny as tiny
    from apap_mi.prior.base import sample_timestep

    seen = []

    def recording(num_train_timesteps, sds, generator, progress=0.0):
        t = sample_timestep(num_train_timesteps, sds, generator, progress)
        seen.append((t, num_train_timesteps))
        return t

    monkeypatch.setattr(tiny, "sample_timestep", recording)
    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    cfg = DeformConfig(iters_first=0, iters_second=40, lora=False, resolution=24, spp=1, sds_t_max=0.25,
                       preset="paper")  # one (t, eps) draw per iteration
    prior = _tiny_prior()
    own = dataclasses.replace(prior.sds)
    r = deform(m, e, cfg, out_dir=tmp_path / "capped", prior=prior, progress=False)
    assert prior.sds == own  # the caller's prior is left as it was
    t, T = np.array(seen).T
    assert len(t) == 40 and t.max() <= round(0.25 * T[0]) and t.min() >= round(own.t_min * T[0])
    assert json.loads((tmp_path / "capped" / "report.json").read_text())["sds"] == {**dataclasses.asdict(own), "t_max": 0.25}
    assert r.config.sds_t_max == 0.25
    deform(m, e, dataclasses.replace(cfg, sds_t_max=None), prior=prior, progress=False)
    assert np.array(seen[40:])[:, 0].max() > 0.25 * T[0]  # the prior's own range reaches higher
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="sds-t-max must lie in"):
            dataclasses.replace(cfg, sds_t_max=bad).resolved(m, e)


def test_timestep_range_falls_linearly_to_t_max_end():
    from apap_mi.prior.base import SDSConfig, timestep_range

    flat = SDSConfig(t_min=0.02, t_max=0.5)
    assert timestep_range(flat, 0.0) == timestep_range(flat, 1.0) == (0.02, 0.5)
    cfg = SDSConfig(t_min=0.02, t_max=0.5, t_max_end=0.1)
    assert timestep_range(cfg, 0.0) == (0.02, 0.5)
    assert timestep_range(cfg, 1.0)[1] == pytest.approx(0.1)
    assert timestep_range(cfg, 0.25)[1] == pytest.approx(0.4)
    assert timestep_range(cfg, 7.0) == timestep_range(cfg, 1.0)  # clamped to the stage


def test_sds_t_max_end_lowers_the_sampled_timesteps_over_the_stage(monkeypatch, tmp_path):
    import apap_mi.prior.tiny as tiny
    from apap_mi.prior.base import sample_timestep

    seen = []

    def recording(num_train_timesteps, sds, generator, progress=0.0):
        t = sample_timestep(num_train_timesteps, sds, generator, progress)
        seen.append((t, num_train_timesteps, progress, sds.t_max, sds.t_max_end))
        return t

    monkeypatch.setattr(tiny, "sample_timestep", recording)
    m = grid_mesh(6, jitter=0.2)
    e = Edit([40], m.V[[40]] + [0.0, 0.1, 0.0], [3], m.V[[3]])
    cfg = DeformConfig(iters_first=0, iters_second=40, lora=False, resolution=24, spp=1, sds_t_max=0.6,
                       sds_t_max_end=0.1, preset="paper")
    prior = _tiny_prior()
    r = deform(m, e, cfg, out_dir=tmp_path / "scheduled", prior=prior, progress=False)
    assert prior.sds.t_max_end is None  # the caller's prior is left as it was
    t, T, progress, t_max, t_max_end = (np.array(x) for x in zip(*seen))
    assert len(t) == 40 and progress[0] == 0.0 and progress[-1] == 1.0 and np.all(np.diff(progress) > 0)
    assert np.all(t <= np.round((0.6 + progress * (0.1 - 0.6)) * T))  # under the falling bound
    assert t[-10:].max() <= round(0.225 * T[0])
    assert json.loads((tmp_path / "scheduled" / "report.json").read_text())["sds"]["t_max_end"] == 0.1
    assert r.config.sds_t_max_end == 0.1
    seen.clear()  # negative control: without a schedule the late timesteps reach higher
    deform(m, e, dataclasses.replace(cfg, sds_t_max_end=0.0), prior=prior, progress=False)
    assert np.array([s[0] for s in seen[-10:]]).max() > round(0.225 * T[0])
    with pytest.raises(DeformError, match="schedule only lowers t_max"):
        deform(m, e, dataclasses.replace(cfg, sds_t_max_end=0.8), prior=prior, progress=False)
    with pytest.raises(ValueError, match="sds-t-max-end must lie in"):
        dataclasses.replace(cfg, sds_t_max_end=1.5).resolved(m, e)


def test_resume_reproduces_uninterrupted_run(inputs, monkeypatch):
    m, e, d = inputs
    cfg = DeformConfig(iters_first=6, iters_second=6, lora=False, resolution=32, spp=1, checkpoint_every=2, frame_every=0,
                       picture_resolution=32, deterministic=True, min_prior_gap=0.0)
    full = deform(m, e, cfg, out_dir=d / "full", prior=_tiny_prior(), progress=False)

    import apap_mi.deform as D

    calls = {"n": 0}
    real = D.handle_loss

    def interrupting(*args):
        calls["n"] += 1
        if calls["n"] == 10:  # stage 2, iteration 3
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(D, "handle_loss", interrupting)
    with pytest.raises(KeyboardInterrupt):
        deform(m, e, cfg, out_dir=d / "part", prior=_tiny_prior(), progress=False)
    assert not (d / "part" / "report.json").exists()
    state = torch.load(d / "part" / "state.pt", weights_only=False)
    assert (state["stage"], state["iteration"]) == (2, 3)
    monkeypatch.setattr(D, "handle_loss", real)
    resumed = deform(m, e, cfg, out_dir=d / "part", resume=True, prior=_tiny_prior(), progress=False)
    assert torch.equal(resumed.J, full.J)
    assert resumed.history["L_h"] == full.history["L_h"] and len(full.history["L_h"]) == 12


def test_missing_weights_no_anchor_nan_target(inputs):
    m, e, d = inputs
    out = d / "bad"
    from apap_mi.prior.sd import ModelNotFoundError

    with pytest.raises(ModelNotFoundError, match="--model"):
        cli(["deform", str(d / "mesh.obj"), "--edit", str(d / "edit.json"), "--prior", "sd", "--model", str(d / "nowhere"),
             "--out", str(out), "--debug"])  # --debug: the error itself, not its one-line print
    assert not (out / "report.json").exists()
    (d / "noanchor.json").write_text(json.dumps({"handles": [{"position": [0, 0, 0], "target": [0, 1, 0]}], "anchors": []}))
    with pytest.raises(EditError, match="no anchors"):
        cli(["deform", str(d / "mesh.obj"), "--edit", str(d / "noanchor.json"), "--prior", "none", "--out", str(out),
             "--debug"])
    with pytest.raises(EditError, match="not finite"):
        deform(m, Edit(e.handle_ids, [[0.0, np.nan, 0.0]], e.anchor_ids, e.anchor_targets), DeformConfig(prior="none"))
    assert not (out / "report.json").exists()


def test_non_finite_loss_stops_with_checkpoint(inputs):
    m, e, d = inputs

    class Exploding(type(_tiny_prior())):
        def sds_loss(self, images, generator=None, progress=0.0, reference=None):
            return images.sum() * float("nan")

    prior = _tiny_prior()
    prior.__class__ = Exploding
    cfg = DeformConfig(iters_first=4, iters_second=4, lora=False, resolution=32, spp=1, checkpoint_every=2, frame_every=0,
                       picture_resolution=32, min_prior_gap=0.0)
    with pytest.raises(DeformError, match="NaN/Inf.*last good checkpoint"):
        deform(m, e, cfg, out_dir=d / "nan", prior=prior, progress=False)
    assert (d / "nan" / "state.pt").is_file() and not (d / "nan" / "report.json").exists()
    assert torch.isfinite(torch.load(d / "nan" / "state.pt", weights_only=False)["J"]).all()


def test_3d_mesh_uses_four_views():
    m = sphere_mesh(1)
    e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [30], m.V[[30]])
    r = deform(m, e, DeformConfig(iters_first=3, iters_second=3, lora=False, resolution=24, spp=1,
                                  skip_second_stage=False), prior=_tiny_prior(), progress=False)
    assert r.config.dim == "3d" and r.config.region_handles is False and r.config.rig == "3d"
    assert r.history["stage"].count(2) == 3  # the SecondStage ran on the 3D rig


def test_shaded_look_shows_the_prior_the_shape_of_a_plain_mesh(tmp_path):
    """A 3D mesh with neither texture nor colours: unlit, the prior gets one flat colour inside the
    outline (and a warning says so); shaded, the colour varies with the surface's orientation."""
    import warnings

    m = sphere_mesh(1)
    e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [30], m.V[[30]])
    spread = {}
    for look in ("unlit", "shaded"):
        prior = _tiny_prior()
        seen = []
        real = prior.sds_loss

        def recording(images, generator=None, progress=0.0, _real=real, _seen=seen):
            _seen.append(images.detach().clone())
            return _real(images, generator, progress)

        prior.sds_loss = recording
        cfg = DeformConfig(iters_first=0, iters_second=2, lora_steps=1, resolution=32, spp=2, look=look,
                           picture_resolution=32, frame_every=0, skip_second_stage=False, w_sds=1.0)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            deform(m, e, cfg, prior=prior, out_dir=tmp_path / look, progress=False)
        flat = [w for w in caught if "flat silhouettes" in str(w.message)]
        assert len(flat) == (1 if look == "unlit" else 0)
        img = seen[0][0]  # (3, H, W) in [0, 1] or [-1, 1]: the centre of the frame shows the mesh
        centre = img[:, 12:20, 12:20].reshape(3, -1)
        spread[look] = float((centre.max(dim=1).values - centre.min(dim=1).values).max())
        rep = json.loads((tmp_path / look / "report.json").read_text())
        assert rep["config"]["look"] == look and rep["lora"].get("look", "unlit") == look
    assert spread["unlit"] < 1e-3 < 0.05 < spread["shaded"]
    with pytest.raises(ValueError, match="look must be one of"):
        DeformConfig(prior="none", look="pbr").resolved(m, e)


def test_cli_resume_from_folder_alone(inputs, monkeypatch):
    m, e, d = inputs
    out = d / "cli_resume"
    import apap_mi.deform as D

    real = D.handle_loss
    calls = {"n": 0}

    def interrupting(*args):
        calls["n"] += 1
        if calls["n"] == 7:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(D, "handle_loss", interrupting)
    args = ["deform", str(d / "mesh.obj"), "--edit", str(d / "edit.json"), "--prior", "none", "--iters-first", "12",
            "--resolution", "32", "--spp", "1", "--checkpoint-every", "4", "--picture-resolution", "32", "--out", str(out)]
    assert cli(args) == 130
    assert not (out / "report.json").exists() and (out / "command.json").is_file()
    monkeypatch.setattr(D, "handle_loss", real)
    assert cli(["deform", "--resume", str(out)]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["iterations"]["first"] == 12
    assert cli(["deform", "--edit", str(d / "edit.json")]) == 2  # "give MESH and --out DIR", one line


def test_on_iteration_sees_every_iteration_and_can_stop_a_resumable_run(inputs, tmp_path):
    """The live-preview hook: called once per iteration with V; returning True stops like Ctrl-C."""
    from apap_mi.deform import StopRequested

    m, e, _ = inputs
    cfg = DeformConfig(prior="none", iters_first=10, frame_every=0, picture_resolution=32)
    seen = []
    deform(m, e, cfg, progress=False, on_iteration=lambda s, i, V: seen.append((s, i, tuple(V.shape))))
    assert seen == [(1, i, (len(m.V), 3)) for i in range(1, 11)]
    with pytest.raises(StopRequested):
        deform(m, e, cfg, out_dir=tmp_path / "run", progress=False, on_iteration=lambda s, i, V: i == 4)
    state = torch.load(tmp_path / "run" / "state.pt", weights_only=False)
    assert (state["stage"], state["iteration"]) == (1, 4)
    r = deform(m, e, cfg, out_dir=tmp_path / "run", resume=True, progress=False)
    full = deform(m, e, cfg, progress=False)
    assert len(r.history["L_h"]) == 10
    np.testing.assert_allclose(r.history["L_h"], full.history["L_h"], rtol=1e-6)
