"""The exemplar prior: its closed-form posterior mean against brute-force references, and SDS on it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from apap_mi.prior.exemplar import ExemplarConfig, ExemplarPrior, read_exemplar_config, save_exemplars
from apap_mi.prior.tiny import add_noise

S = 8


def _exemplars(n=4, seed=0):
    """n random coloured squares of different sizes over black, labels 0, 0, 1, 1, ..."""
    rng = np.random.default_rng(seed)
    images = np.zeros((n, S, S, 3), np.uint8)
    masks = np.zeros((n, S, S), np.uint8)
    for i in range(n):
        lo, hi = 1 + i % 3, S - 1 - (i // 2) % 2
        masks[i, lo:hi, lo:hi] = 255
        images[i, lo:hi, lo:hi] = rng.integers(0, 256, 3)
    return images, masks, np.arange(n) // 2


def _composite(images, masks, i, bg):
    rgb = torch.as_tensor(images[i]).permute(2, 0, 1).float() / 255
    m = torch.as_tensor(masks[i]).float()[None] / 255
    return ((rgb + (1 - m) * torch.as_tensor(bg).view(3, 1, 1)) * 2 - 1)[None]


def _prior(n=4, **config):
    images, masks, labels = _exemplars(n)
    prior = ExemplarPrior(images, masks, labels, ("a", "b"), ExemplarConfig(image_size=S, **config), category="b")
    return prior, images, masks


def test_posterior_mean_of_a_lightly_noised_exemplar_is_that_exemplar_over_its_background():
    prior, images, masks = _prior()
    x0 = _composite(images, masks, 3, [0.2, 0.5, 0.9])
    t = torch.tensor([50])
    a = prior.alphas_cumprod[t]
    x_t = add_noise(x0, torch.randn(x0.shape, generator=torch.Generator().manual_seed(0)), a)
    right = prior.posterior_mean(x_t, a, torch.tensor([1]))
    wrong = prior.posterior_mean(x_t, a, torch.tensor([0]))  # class 'a' has other squares only
    assert (right - x0).abs().max() < 0.05
    assert (wrong - x0).abs().max() > 0.5


def test_posterior_mean_matches_brute_force_integration_over_exemplars_and_background():
    """E[x0 | x_t] by summing over exemplars and their mirror images and integrating the background colour on a
    grid (a flat prior on a wide range, as the closed form assumes), at a noise level where several exemplars share
    the weight."""
    prior, images, masks = _prior()
    t = torch.tensor([600])
    a = prior.alphas_cumprod[t]
    x_t = add_noise(_composite(images, masks, 2, [0.4, 0.4, 0.4]), torch.randn(1, 3, S, S, generator=torch.Generator().manual_seed(1)), a)
    y, var = (x_t / a.sqrt())[0].double(), float((1 - a) / a)
    grid = torch.linspace(-6, 7, 4001, dtype=torch.float64)
    log_z, means = [], []
    for i, flip in ((2, False), (3, False), (2, True), (3, True)):  # class 'b'
        u = torch.as_tensor(images[i]).permute(2, 0, 1).double() / 255 * 2 - 1
        n = 1 - torch.as_tensor(masks[i]).double() / 255
        if flip:
            u, n = u.flip(-1), n.flip(-1)
        lz, mean = 0.0, torch.empty(3, S, S, dtype=torch.float64)
        for c in range(3):
            x = u[c][None] + 2 * n[None] * grid.view(-1, 1, 1)  # (G, S, S)
            ll = -((y[c][None] - x) ** 2).sum((1, 2)) / (2 * var)
            p = torch.softmax(ll, 0)
            lz += float(torch.logsumexp(ll, 0))
            mean[c] = (p.view(-1, 1, 1) * x).sum(0)
        log_z.append(lz)
        means.append(mean)
    w = torch.softmax(torch.tensor(log_z), 0)
    reference = sum(wi * m for wi, m in zip(w, means))
    ours = prior.posterior_mean(x_t, a, torch.tensor([1]))[0].double()
    # the closed form clamps each exemplar's background to [0, 1]; at this noise the grid's mean stays inside it
    assert torch.allclose(ours, reference, atol=2e-3), float((ours - reference).abs().max())
    assert float(w.sort().values[-2]) > 0.02  # several exemplars matter, so the weights were tested, not only a winner


def test_bandwidth_moves_the_posterior_mean_towards_the_input():
    prior, images, masks = _prior(bandwidth=1e3)
    t = torch.tensor([300])
    a = prior.alphas_cumprod[t]
    x_t = torch.randn(1, 3, S, S, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(prior.posterior_mean(x_t, a, torch.tensor([1])), x_t / a.sqrt(), atol=1e-4)


def test_sds_gradient_pulls_a_shifted_exemplar_back_and_vanishes_at_the_exemplar():
    prior, images, masks = _prior()
    prior.sds = dataclasses.replace(prior.sds, t_max=0.5)  # the embedded preset's range
    x0 = (_composite(images, masks, 3, [0.3, 0.6, 0.3]) + 1) / 2  # image space [0, 1]
    shifted = x0.roll(1, dims=-2)  # down one pixel (a sideways shift can equal a mirror image)

    def grad(img):
        x = img.clone().requires_grad_(True)
        g = torch.Generator().manual_seed(0)
        sum(prior.sds_loss(x, g) for _ in range(32)).backward()
        return x.grad

    g_shifted, g_exact = grad(shifted), grad(x0)
    away = (shifted - x0).flatten()
    cos = float(g_shifted.flatten() @ away / (g_shifted.norm() * away.norm()))
    assert cos > 0.8  # descending the gradient moves the image back towards the exemplar
    assert g_exact.norm() < 0.1 * g_shifted.norm()


def test_save_and_load_round_trip(tmp_path):
    images, masks, labels = _exemplars()
    config = ExemplarConfig(image_size=S, bandwidth=0.1)
    save_exemplars(tmp_path, images, masks, labels, ("a", "b"), config)
    assert read_exemplar_config(tmp_path) == config
    prior = ExemplarPrior.load(tmp_path, object_name="a b c")  # the category the name mentions
    assert prior.category == "a" and prior.exemplar == config
    with pytest.raises(FileNotFoundError, match="holds no exemplars.npz"):
        ExemplarPrior.load(tmp_path / "missing")


def test_each_rig_is_scored_against_the_exemplars_rendered_from_it(tmp_path):
    """A set with '2d' and '3d' exemplars: for_rig picks the kind (a copy; the 2D rigs share one kind), the posterior
    mean of a noised '3d' exemplar is that exemplar only under the '3d' kind, the kinds survive save and load, and a
    rig the set has no renders of is refused with the command that makes them."""
    images, masks, labels = _exemplars(8)
    kinds = np.array(["2d"] * 4 + ["3d"] * 4)
    labels = np.array([0, 0, 1, 1] * 2)
    save_exemplars(tmp_path, images, masks, labels, ("a", "b"), ExemplarConfig(image_size=S), kinds=kinds)
    prior = ExemplarPrior.load(tmp_path, category="b")
    assert prior.kind == "2d" and prior.kinds_present == ("2d", "3d")
    assert prior.for_rig("2d_far") is prior and prior.for_rig("3d").kind == "3d" and prior.kind == "2d"
    x0 = _composite(images, masks, 7, [0.2, 0.5, 0.9])  # a '3d' exemplar of 'b'
    t = torch.tensor([50])
    a = prior.alphas_cumprod[t]
    x_t = add_noise(x0, torch.randn(x0.shape, generator=torch.Generator().manual_seed(0)), a)
    assert (prior.for_rig("3d").posterior_mean(x_t, a, torch.tensor([1])) - x0).abs().max() < 0.05
    assert (prior.posterior_mean(x_t, a, torch.tensor([1])) - x0).abs().max() > 0.3  # the '2d' squares of 'b' differ
    flat = ExemplarPrior(images[:4], masks[:4], labels[:4], ("a", "b"), ExemplarConfig(image_size=S))
    with pytest.raises(ValueError, match="no renders of the '3d' rig.*render --kind 3d.*--kinds 2d 3d"):
        flat.for_rig("3d")


def test_bad_input_is_refused():
    images, masks, labels = _exemplars()
    with pytest.raises(ValueError, match="bandwidth"):
        ExemplarPrior(images, masks, labels, ("a", "b"), ExemplarConfig(image_size=S, bandwidth=-1.0))
    with pytest.raises(ValueError, match="as many"):
        ExemplarPrior(images, masks[:2], labels, ("a", "b"), ExemplarConfig(image_size=S))
    assert math.isfinite(float(ExemplarPrior(images, masks, labels, ("a", "b"), ExemplarConfig(image_size=S)).alphas_cumprod[0]))


def test_framed_puts_a_shape_in_its_unit_box_and_holds_the_box_in_the_gradient():
    from apap_mi.deform import framed
    from apap_mi.geometry.mesh import unit_box

    V = torch.rand(20, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    unit = torch.as_tensor(unit_box(V.numpy()).to_unit(V.numpy()))
    assert torch.allclose(framed(unit), unit)  # a shape in its unit box is left as it is
    moved = (2.5 * V + torch.tensor([0.3, -1.0, 0.2], dtype=torch.float64)).requires_grad_(True)
    assert torch.allclose(framed(moved), unit)  # framing forgets the shape's size and place
    framed(moved)[:, 1].sum().backward()
    box = (moved.detach().max(0).values - moved.detach().min(0).values).max()
    assert torch.allclose(moved.grad[:, 1], torch.full((20,), 1 / float(box), dtype=torch.float64))
    assert torch.count_nonzero(moved.grad[:, [0, 2]]) == 0


def test_the_shipped_set_knows_the_synth_families():
    from apap_mi.prior.exemplar import exemplar_categories
    from apap_mi.prior.factory import load_prior
    from apap_mi.synth import CATEGORIES

    assert set(exemplar_categories()) == set(CATEGORIES)
    prior = load_prior("exemplar", object_name="a tall floor lamp", device="cpu", model=None)
    assert prior.category == "floor_lamp" and prior.knows_object and not prior.supports_finetune
    assert prior.kinds_present == ("2d", "3d") and prior.kind == "2d" and prior.for_rig("3d").kind == "3d"


def test_deform_with_the_exemplar_prior_from_the_command_line(tmp_path):
    """`apap-mi deform --prior exemplar --sds-frame shape` as a user types it: a SecondStage runs, the report names
    the prior and the framing; a framing that does not exist stops with argparse's choices."""
    import json
    import subprocess
    import sys

    from apap_mi.commands.demo import sample_dir

    sample = sample_dir()
    base = [sys.executable, "-m", "apap_mi.cli", "deform", str(sample / "mesh.obj"), "--edit", str(sample / "edit.json"),
            "--prior", "exemplar", "--iters-first", "20", "--iters-second", "5", "--spp", "1", "--frame-every", "0",
            "--picture-resolution", "32"]
    run = subprocess.run(base + ["--sds-frame", "shape", "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    text = json.dumps(report)
    assert '"exemplar"' in text and '"shape"' in text
    assert "SDS" in run.stderr and "Traceback" not in run.stderr
    bad = subprocess.run(base + ["--sds-frame", "box", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice: 'box'" in bad.stderr and "Traceback" not in bad.stderr
    missing = subprocess.run(base + ["--model", str(tmp_path / "nowhere"), "--out", str(tmp_path / "m")],
                             capture_output=True, text=True)
    lines = missing.stderr.strip().splitlines()
    assert missing.returncode == 2 and "Traceback" not in missing.stderr, missing.stderr[-2000:]
    assert lines[-1].startswith("apap-mi: error: --model") and "holds no exemplars.npz" in lines[-1]
    images, masks, labels = _exemplars()  # a set of the 2D rig only, seen through the 3D rig's cameras
    save_exemplars(tmp_path / "flat", images, masks, labels, ("table", "b"), ExemplarConfig(image_size=S))
    rig = subprocess.run(base + ["--model", str(tmp_path / "flat"), "--rig", "3d", "--out", str(tmp_path / "r")],
                         capture_output=True, text=True)
    lines = rig.stderr.strip().splitlines()
    assert rig.returncode == 2 and "Traceback" not in rig.stderr, rig.stderr[-2000:]
    assert "no renders of the '3d' rig" in lines[-1] and "render --kind 3d" in lines[-1]


def test_local_gaussian_keeps_a_shape_between_exemplars_and_removes_what_is_across_them():
    """Exemplars on a line (uniform grey levels 0.1 .. 0.9, fully covered): an image between two of them is a likely
    one for the local Gaussian of its nearest (neighbours 4) and stays, where the bare exemplars (neighbours 0) snap it
    to the nearer one; a pattern across the line is removed by both."""
    levels = np.linspace(0.1, 0.9, 9)
    images = np.stack([np.full((S, S, 3), round(255 * v), np.uint8) for v in levels])
    masks = np.full((9, S, S), 255, np.uint8)
    labels = np.zeros(9, np.int64)
    checker = torch.tensor([[(-1.0) ** (i + j) for j in range(S)] for i in range(S)]).expand(1, 3, S, S)
    between = torch.full((1, 3, S, S), 2 * 0.55 - 1)  # model space, halfway between 0.5 and 0.6
    t = torch.tensor([20])
    means = {}
    for k in (0, 4):
        prior = ExemplarPrior(images, masks, labels, ("grey",), ExemplarConfig(image_size=S, neighbours=k), category="grey")
        a = prior.alphas_cumprod[t]
        for name, x0 in (("between", between), ("across", between + 0.1 * checker)):
            means[k, name] = prior.posterior_mean(a.sqrt() * x0, a, torch.tensor([0]))  # the noiseless x_t
    assert (means[4, "between"] - between).abs().max() < 0.01
    assert (means[0, "between"] - between).abs().max() > 0.09  # snapped to a grey level 0.05 away (x2 in model space)
    assert (means[4, "across"] - between).abs().max() < 0.01
