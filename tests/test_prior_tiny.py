"""The embedded DDPM prior: config checks, SDS against a direct computation, save/load, training and
resume, the train-prior command, and the weights shipped with the package."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from apap_mi.prior.base import SDSConfig, guided_noise
from apap_mi.prior.tiny import (
    TinyPrior,
    TinyPriorConfig,
    default_weights_dir,
    load_tiny,
    match_category,
    save_tiny,
)
from apap_mi.synth.benchmark import REFERENCE_SEEDS
from apap_mi.prior.train_tiny import (
    RenderSet,
    TrainConfig,
    composite_batch,
    evaluate_loss,
    lr_factor,
    train,
)


@pytest.fixture(autouse=True)
def one_thread():
    """These models are tiny: on a loaded 2-core machine one thread is several times faster than two."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(categories=("table", "mug")) -> TinyPriorConfig:
    return TinyPriorConfig(categories=categories, image_size=8, block_out_channels=(8, 16), norm_num_groups=4,
                           attention_head_dim=8, attention_levels=1)


def toy_renders(n_per_class: int, size: int = 8, seed: int = 0) -> RenderSet:
    """Class 0: a bright box in the lower half; class 1: a dark disc in the centre. Over black + masks."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    images, masks, labels = [], [], []
    for c in range(2):
        for _ in range(n_per_class):
            if c == 0:
                w = rng.integers(2, size // 2)
                m = (yy >= size // 2) & (np.abs(xx - size / 2 + 0.5) < w)
                col = np.array([220, 180, 60])
            else:
                r = rng.uniform(1.5, size / 3)
                m = (yy - size / 2 + 0.5) ** 2 + (xx - size / 2 + 0.5) ** 2 < r * r
                col = np.array([40, 60, 160])
            masks.append((m * 255).astype(np.uint8))
            images.append((m[..., None] * col).astype(np.uint8))
            labels.append(c)
    n = len(images)
    return RenderSet(np.stack(images), np.stack(masks), np.array(labels), np.arange(n), np.zeros(n, np.int64),
                     np.array(["2d"] * n), ("table", "mug"))


# -- configuration and classes ---------------------------------------------------------------------
def test_config_rejects_bad_widths_and_sizes():
    with pytest.raises(ValueError, match="divisible by norm_num_groups"):
        TinyPriorConfig(block_out_channels=(12, 32), norm_num_groups=8, attention_head_dim=4, image_size=8)
    with pytest.raises(ValueError, match="image_size 10 must be divisible"):
        TinyPriorConfig(block_out_channels=(8, 16, 16), norm_num_groups=4, attention_head_dim=8, image_size=10)
    with pytest.raises(ValueError, match="duplicates"):
        TinyPriorConfig(categories=("a", "a"))


def test_categories_and_null_class():
    prior = TinyPrior.from_config(tiny_config())
    assert prior.class_index("Mug") == 1 and prior.class_index(None) == 2 == prior.config.null_class
    with pytest.raises(ValueError, match="trained on \\['table', 'mug'\\]"):
        prior.set_category("giraffe")
    assert match_category("dining_table_03", ("table", "mug")) == "table"
    assert match_category("Mugs", ("table", "mug")) == "mug"
    assert match_category("giraffe", ("table", "mug")) is None
    assert match_category("Floor lamp", ("floor_lamp",)) == "floor_lamp" == match_category("floor_lamp_3", ("floor_lamp",))
    assert match_category("lamp", ("floor_lamp",)) is None  # a part of a category name is not that category
    assert match_category("dining tables", ("table",)) == "table" and match_category("tablet", ("table",)) is None


# -- SDS --------------------------------------------------------------------------------------------
def test_every_prior_carries_its_sds_settings():
    """``Prior.sds`` is part of the interface: deform() reads and replaces it without guards."""
    from apap_mi.prior.base import NoPrior, Prior
    from apap_mi.prior.tiny import TinySDSConfig

    assert Prior.__annotations__["sds"] in (SDSConfig, "SDSConfig")
    assert type(TinyPrior.from_config(tiny_config()).sds) is TinySDSConfig
    assert NoPrior().sds == SDSConfig() and NoPrior().sds is not NoPrior().sds  # one per instance


def test_sds_gradient_matches_direct_computation():
    """d L / d image == 2 w(t)(eps_hat - eps) / numel, recomputed with separate cond/uncond UNet calls."""
    cfg = tiny_config()
    sds = SDSConfig(guidance_scale=2.5, grad_clip=0.3)  # a small clip so the clamp is exercised
    prior = TinyPrior.from_config(cfg, seed=3, category="mug", sds=sds)
    images = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(1), requires_grad=True)
    prior.sds_loss(images, generator=torch.Generator().manual_seed(7)).backward()

    g = torch.Generator().manual_seed(7)
    T = cfg.num_train_timesteps
    t = int(torch.randint(round(sds.t_min * T), round(sds.t_max * T) + 1, (1,), generator=g))
    eps = torch.randn((2, 3, 8, 8), generator=g)
    ab = prior.scheduler.alphas_cumprod[t]
    x0 = images.detach() * 2 - 1
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    tt = torch.full((2,), t)
    with torch.no_grad():
        e_c = prior.unet(x_t, tt, class_labels=torch.tensor([1, 1])).sample
        e_u = prior.unet(x_t, tt, class_labels=torch.tensor([2, 2])).sample
    expected = ((1 - ab) * (guided_noise(e_c, e_u, 2.5) - eps)).clamp(-0.3, 0.3)
    assert (expected.abs() == 0.3).any() and (expected.abs() < 0.3).any()
    scale = 2 / expected.numel()  # d x0 / d image = 2, and the surrogate's mean divides by numel
    # batched (cond, uncond) vs separate UNet calls differ by float32 rounding only
    torch.testing.assert_close(images.grad, scale * expected, rtol=0, atol=scale * 0.3 * 1e-4)


def test_averaged_draws_are_the_mean_of_single_draws_and_reduce_the_variance():
    """sds.draws = K: the gradient is the mean over K (t, eps) draws (the documented draw order: K
    timesteps, then the noise of all draws), and its variance over seeds is about 1/K of one draw's."""
    import dataclasses

    cfg = tiny_config()
    prior = TinyPrior.from_config(cfg, seed=3, category="mug", sds=SDSConfig(guidance_scale=2.5, t_max=0.5))
    images = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(1))

    def grad(p, seed):
        x = images.clone().requires_grad_(True)
        p.sds_loss(x, generator=torch.Generator().manual_seed(seed)).backward()
        return x.grad

    K = 4
    prior_k = TinyPrior.from_config(cfg, seed=3, category="mug", sds=dataclasses.replace(prior.sds, draws=K))
    g = torch.Generator().manual_seed(5)
    T = cfg.num_train_timesteps
    ts = [int(torch.randint(round(0.02 * T), round(0.5 * T) + 1, (1,), generator=g)) for _ in range(K)]
    eps = torch.randn((K, 3, 8, 8), generator=g)
    x0 = images * 2 - 1
    direct = []
    for t, e in zip(ts, eps):
        ab = prior.scheduler.alphas_cumprod[t]
        x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * e[None]
        with torch.no_grad():
            e_c = prior.unet(x_t, torch.tensor([t]), class_labels=torch.tensor([1])).sample
            e_u = prior.unet(x_t, torch.tensor([t]), class_labels=torch.tensor([2])).sample
        direct.append(((1 - ab) * (guided_noise(e_c, e_u, 2.5) - e[None])).clamp(-2, 2))
    expected = torch.stack(direct).mean(dim=0) * 2 / x0.numel()
    torch.testing.assert_close(grad(prior_k, 5), expected, rtol=1e-4, atol=1e-8)

    one = torch.stack([grad(prior, s) for s in range(40)])
    avg = torch.stack([grad(prior_k, s) for s in range(40)])
    ratio = float(avg.var(dim=0).mean() / one.var(dim=0).mean())
    assert 0.1 < ratio < 0.45, ratio  # 1/K = 0.25, with the sampling error of 40 seeds


def test_dds_gradient_is_the_difference_of_the_two_sds_gradients_and_zero_at_its_reference():
    """sds_variant 'dds': with a reference, the same (t, eps) noise both images, so the gradient is
    w(t)(eps_hat(x_t) - eps_hat(x_t^ref)) = SDS(x) - SDS(x_ref) with the same draws (eps cancels; no
    clamp binds at clip 1e9). An image scored against itself gets exactly zero; without a reference the
    same image does not (negative control). Its variance over seeds near the reference is far below SDS's."""
    cfg = tiny_config()
    sds = SDSConfig(guidance_scale=2.5, grad_clip=1e9, draws=2)
    prior = TinyPrior.from_config(cfg, seed=3, category="mug", sds=sds)
    images = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(1))
    reference = (images + 0.05 * torch.randn(images.shape, generator=torch.Generator().manual_seed(2))).clamp(0, 1)

    def grad(x, seed, ref=None):
        x = x.clone().requires_grad_(True)
        prior.sds_loss(x, generator=torch.Generator().manual_seed(seed), reference=ref).backward()
        return x.grad

    scale = 2 / images.numel()
    torch.testing.assert_close(grad(images, 5, reference), grad(images, 5) - grad(reference, 5),
                               rtol=0, atol=scale * 1e-4)
    assert grad(images, 5, images).abs().max() == 0
    assert grad(images, 5).abs().max() > 100 * scale * 1e-4
    dds = torch.stack([grad(images, s, reference) for s in range(24)])
    plain = torch.stack([grad(images, s) for s in range(24)])
    assert float(dds.var(dim=0).mean()) < 0.05 * float(plain.var(dim=0).mean())
    with pytest.raises(ValueError, match="reference must have"):
        prior.sds_loss(images, reference=reference[..., :4])


def test_implied_noise_of_the_one_step_prediction_is_the_prediction_itself():
    """k = 1 of ``SDSConfig.denoise_steps`` is Eqn. 6: the noise implied by x0_hat = (x_t - sqrt(1 - a) eps_hat)
    / sqrt(a) is eps_hat, so w(t)(implied - eps) is the SDS gradient; another x0_hat implies another noise."""
    from apap_mi.prior.base import implied_noise

    g = torch.Generator().manual_seed(0)
    x_t, eps_hat = torch.randn(2, 3, 8, 8, generator=g), torch.randn(2, 3, 8, 8, generator=g)
    a = torch.tensor([0.3, 0.9])
    x0_hat = (x_t - (1 - a).view(-1, 1, 1, 1).sqrt() * eps_hat) / a.view(-1, 1, 1, 1).sqrt()
    torch.testing.assert_close(implied_noise(x_t, x0_hat, a), eps_hat, rtol=1e-5, atol=1e-5)
    assert (implied_noise(x_t, x0_hat + 0.1, a) - eps_hat).abs().min() > 0.01


def test_denoise_steps_score_the_render_against_the_ddim_chain_of_diffusers():
    """``sds.denoise_steps`` = 2 at t = T/2: the gradient is w(t)(implied - eps) for the x0_hat that diffusers'
    DDIMScheduler reaches from x_t in two guided steps (t -> T/4 -> its pred_original_sample), an independent
    reference for the chain; it differs from the one-step gradient of the same draw (negative control). With
    DDS the reference is still a fixed point: an image scored against itself gets exactly zero."""
    from diffusers import DDIMScheduler

    cfg = tiny_config()
    T = cfg.num_train_timesteps
    assert T % 4 == 0
    sds = SDSConfig(t_min=0.5, t_max=0.5, guidance_scale=2.5, grad_clip=1e9, denoise_steps=2)
    prior = TinyPrior.from_config(cfg, seed=3, category="mug", sds=sds)
    images = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(1))

    def grad(p, ref=None):
        x = images.clone().requires_grad_(True)
        p.sds_loss(x, generator=torch.Generator().manual_seed(5), reference=ref).backward()
        return x.grad

    g = torch.Generator().manual_seed(5)
    t = int(torch.randint(T // 2, T // 2 + 1, (1,), generator=g))
    eps = torch.randn((1, 3, 8, 8), generator=g)
    ab = prior.scheduler.alphas_cumprod
    x_t = ab[t].sqrt() * (images * 2 - 1) + (1 - ab[t]).sqrt() * eps
    ddim = DDIMScheduler(num_train_timesteps=T, beta_schedule=cfg.beta_schedule, clip_sample=False)
    ddim.set_timesteps(4)
    assert t == T // 2 and T // 2 - ddim.config.num_train_timesteps // 4 == T // 4

    def guided(x, step):
        with torch.no_grad():
            e_c = prior.unet(x, torch.tensor([step]), class_labels=torch.tensor([1])).sample
            e_u = prior.unet(x, torch.tensor([step]), class_labels=torch.tensor([2])).sample
        return guided_noise(e_c, e_u, 2.5)

    x_mid = ddim.step(guided(x_t, t), t, x_t).prev_sample
    x0_hat = ddim.step(guided(x_mid, T // 4), T // 4, x_mid).pred_original_sample
    implied = (x_t - ab[t].sqrt() * x0_hat) / (1 - ab[t]).sqrt()
    expected = (1 - ab[t]) * (implied - eps) * 2 / images.numel()
    torch.testing.assert_close(grad(prior), expected, rtol=1e-4, atol=1e-7)
    one_step = TinyPrior.from_config(cfg, seed=3, category="mug", sds=dataclasses.replace(sds, denoise_steps=1))
    assert (grad(one_step) - grad(prior)).abs().max() > 1e-3 * expected.abs().max()
    assert grad(prior, images).abs().max() == 0


def test_sds_gradient_reaches_a_larger_render_through_the_resize():
    prior = TinyPrior.from_config(tiny_config(), category="table")
    images = torch.rand(1, 3, 32, 32, requires_grad=True)
    prior.sds_loss(images, generator=torch.Generator().manual_seed(0)).backward()
    assert torch.isfinite(images.grad).all() and images.grad.abs().sum() > 0
    assert not any(p.requires_grad for p in prior.unet.parameters())  # the prior itself is frozen


def test_channels_last_weights_predict_what_the_contiguous_network_does():
    """The prior keeps its UNet in channels_last (faster convolutions on a CPU); its predictions are the
    contiguous network's to float32 rounding, and a different class (the negative control) is not."""
    import copy

    prior = TinyPrior.from_config(tiny_config(), seed=2, category="mug")
    conv = prior.unet.conv_in.weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    plain = copy.deepcopy(prior.unet).to(memory_format=torch.contiguous_format)
    x_t = torch.randn(3, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([10, 400, 900])
    eps_c, eps_u = prior.predict_noise(x_t, t, prior.class_index("mug"))
    with torch.no_grad():
        want_c = plain(x_t, t, class_labels=torch.tensor([1, 1, 1])).sample
        other = plain(x_t, t, class_labels=torch.tensor([0, 0, 0])).sample
    torch.testing.assert_close(eps_c, want_c, rtol=0, atol=1e-5)
    assert (eps_c - other).abs().max() > 1e-3 and (eps_c - eps_u).abs().max() > 1e-3


def _prior_with_adapter(seed: int = 2, scope: str = "attention") -> TinyPrior:
    """A tiny prior with a LoRA (on the layers of ``scope``) whose B is not zero, so that the adapter
    changes its predictions."""
    from apap_mi.prior.lora import SCOPE_TARGETS, LoRATrainConfig

    prior = TinyPrior.from_config(tiny_config(), seed=seed, category="mug",
                                  lora=LoRATrainConfig(target_modules=SCOPE_TARGETS[scope]))
    prior.finetune(torch.rand(2, 3, 16, 16), torch.ones(2, 1, 16, 16), steps=1,
                   generator=torch.Generator().manual_seed(0), progress=False)
    with torch.no_grad():
        for name, p in prior.unet.named_parameters():
            if "lora_B" in name:
                p.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(1))
    return prior


@pytest.mark.parametrize("scope", ["attention", "attention+resnets"])
def test_fixed_weights_predict_what_the_module_does_through_a_graph_made_once_per_shape(scope):
    """Inside fixed_weights() the noise predictions run a frozen graph of the UNet with its LoRA folded into
    its weights (on the attention projections, or on the ResNet convolutions too): the same
    numbers as the module for inputs other than those it was traced with (another x, t and class: nothing
    of the first call is baked in), and the same SDS and DDS losses and gradients. That the graph is what
    runs: with the module's forward broken after the first call, predictions of that shape still come;
    after the block they fail (the negative control). Training inside the block is refused."""
    prior = _prior_with_adapter(scope=scope)
    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.randn(3, 3, 8, 8, generator=g), torch.randn(3, 3, 8, 8, generator=g)
    t1, t2 = torch.tensor([10, 400, 900]), torch.tensor([700, 5, 333])
    mug, table = prior.class_index("mug"), prior.class_index("table")
    want = [prior.predict_noise(x1, t1, mug), prior.predict_noise(x2, t2, table)]
    images, reference = torch.rand(1, 3, 16, 16, generator=g), torch.rand(1, 3, 16, 16, generator=g)

    def losses() -> list[tuple[torch.Tensor, torch.Tensor]]:
        out = []
        for kwargs in ({}, {"reference": reference}):
            x = images.clone().requires_grad_(True)
            loss = prior.sds_loss(x, generator=torch.Generator().manual_seed(3), **kwargs)
            loss.backward()
            out.append((loss.detach(), x.grad))
        return out

    def broken(*args, **kwargs):
        raise AssertionError("the module ran")

    eager = losses()
    with prior.fixed_weights():
        traced = losses()
        got = [prior.predict_noise(x1, t1, mug)]
        prior.unet.forward = broken
        got.append(prior.predict_noise(x2, t2, table))
        with pytest.raises(RuntimeError, match="inside fixed_weights"):
            prior.finetune(torch.rand(1, 3, 16, 16), torch.ones(1, 1, 16, 16), steps=1, progress=False)
    with pytest.raises(AssertionError, match="the module ran"):
        prior.predict_noise(x1, t1, mug)
    for (got_c, got_u), (want_c, want_u) in zip(got, want):
        torch.testing.assert_close(got_c, want_c, rtol=0, atol=1e-6)
        torch.testing.assert_close(got_u, want_u, rtol=0, atol=1e-6)
    assert (want[0][0] - want[1][0]).abs().max() > 1e-3  # the inputs differ enough to tell a baked-in one
    for (loss, grad), (want_loss, want_grad) in zip(traced, eager):
        torch.testing.assert_close(loss, want_loss, rtol=0, atol=1e-7)
        torch.testing.assert_close(grad, want_grad, rtol=0, atol=1e-7)
    assert (eager[0][1] - eager[1][1]).abs().max() > 1e-6  # SDS and DDS differ: two checks, not one


def test_sds_rejects_wrong_shape():
    prior = TinyPrior.from_config(tiny_config())
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        prior.sds_loss(torch.rand(3, 8, 8))


# -- save / load ------------------------------------------------------------------------------------
def test_save_load_gives_identical_outputs(tmp_path):
    prior = TinyPrior.from_config(tiny_config(), seed=5)
    prior.save(tmp_path / "w", extra={"note": "test"})
    loaded = TinyPrior(tmp_path / "w", category="table")
    x = torch.randn(2, 3, 8, 8)
    t = torch.tensor([10, 900])
    y = torch.tensor([0, 2])
    with torch.no_grad():
        torch.testing.assert_close(loaded.unet(x, t, class_labels=y).sample, prior.unet(x, t, class_labels=y).sample,
                                   rtol=0, atol=0)
    assert loaded.config == prior.config
    assert json.loads((tmp_path / "w" / "config.json").read_text())["training"] == {"note": "test"}


def test_missing_weights_error_says_where_and_how(tmp_path):
    with pytest.raises(FileNotFoundError, match="train-prior"):
        TinyPrior(tmp_path)


def test_mismatched_weights_are_reported(tmp_path):
    save_tiny(tmp_path, tiny_config(), TinyPrior.from_config(tiny_config(("a", "b", "c"))).unet)
    with pytest.raises(ValueError, match="does not match the architecture"):
        load_tiny(tmp_path)


# -- training ---------------------------------------------------------------------------------------
def test_composite_batch_backgrounds_and_flips():
    data = toy_renders(2)
    imgs, masks = torch.from_numpy(data.images), torch.from_numpy(data.masks)
    g = torch.Generator().manual_seed(0)
    x = composite_batch(imgs, masks, g, flip=False)
    bg = torch.rand((4, 3), generator=torch.Generator().manual_seed(0)) * 2 - 1
    covered = masks[:, None].expand(-1, 3, -1, -1) == 255
    torch.testing.assert_close(x[covered], (imgs.permute(0, 3, 1, 2).float() / 255 * 2 - 1)[covered])
    torch.testing.assert_close(x.permute(0, 2, 3, 1)[masks == 0], bg[:, None, None].expand(-1, 8, 8, -1)[masks == 0])
    # flips mirror whole images: each output equals the unflipped composite or its mirror
    xf = composite_batch(imgs, masks, torch.Generator().manual_seed(0), flip=True)
    for a, b in zip(x, xf):
        assert torch.equal(a, b) or torch.equal(a.flip(-1), b)


def test_lr_schedule_warms_up_and_decays():
    cfg = TrainConfig(steps=100, warmup_steps=10, final_lr_fraction=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(99, cfg) == pytest.approx(0.1, abs=0.01) and lr_factor(50, cfg) < 1.0


def test_training_lowers_the_heldout_loss(tmp_path):
    data, heldout = toy_renders(16, seed=0), toy_renders(4, seed=1)
    cfg = TrainConfig(steps=60, batch_size=16, lr=3e-3, warmup_steps=5, ema_decay=0.0, checkpoint_every=60,
                      eval_timesteps=(100, 500), eval_images=8)
    model_cfg = tiny_config()
    untrained = TinyPrior.from_config(model_cfg, seed=cfg.seed)
    before = evaluate_loss(untrained.unet, untrained.alphas_cumprod, heldout, cfg.eval_timesteps, 8)
    state = train(tmp_path, data, heldout, model_cfg, cfg, progress=False)
    after = state.evals[-1]["heldout_eval"]
    assert after < 0.7 * before, (before, after)
    assert (tmp_path / "loss.png").is_file() and (tmp_path / "log.jsonl").is_file()
    trained = TinyPrior(tmp_path / "final")
    assert evaluate_loss(trained.unet, trained.alphas_cumprod, heldout, cfg.eval_timesteps, 8) == pytest.approx(after)
    summary = json.loads((tmp_path / "final" / "config.json").read_text())["training"]
    assert summary["steps"] == 60 and summary["train_images"] == 32


def test_resume_continues_exactly(tmp_path):
    data = toy_renders(4)
    cfg = TrainConfig(steps=6, batch_size=4, warmup_steps=2, checkpoint_every=3, eval_timesteps=(500,), eval_images=4)
    train(tmp_path / "a", data, None, tiny_config(), cfg, progress=False)
    train(tmp_path / "b", data, None, tiny_config(), cfg, progress=False, stop_after=2)  # pause between checkpoints
    with pytest.raises(FileExistsError, match="--resume"):
        train(tmp_path / "b", data, None, tiny_config(), cfg, progress=False)
    state = train(tmp_path / "b", data, None, tiny_config(), cfg, resume=True, progress=False)
    assert state.step == 6 and len(state.train_loss) == 6
    a, b = load_tiny(tmp_path / "a" / "final")[1], load_tiny(tmp_path / "b" / "final")[1]
    for (k, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), k
    with pytest.raises(ValueError, match="other settings"):
        train(tmp_path / "b", data, None, tiny_config(), TrainConfig(steps=7, batch_size=4), resume=True, progress=False)


def test_train_prior_command_on_given_data(tmp_path):
    from apap_mi.cli import main

    toy_renders(4).save(tmp_path / "d.npz")
    toy_renders(2, seed=1).save(tmp_path / "h.npz")
    args = ["train-prior", "--out", str(tmp_path / "run"), "--data", str(tmp_path / "d.npz"), "--heldout-data",
            str(tmp_path / "h.npz"), "--steps", "4", "--batch-size", "4", "--checkpoint-every", "2", "--image-size", "8",
            "--channels", "8,16", "--norm-groups", "4", "--head-dim", "8", "--no-progress"]
    assert main(args) == 0
    for name in ("checkpoint.pt", "loss.png", "samples.png", "log.jsonl", "final/unet.safetensors"):
        assert (tmp_path / "run" / name).is_file(), name
    assert len((tmp_path / "run" / "log.jsonl").read_text().splitlines()) == 2
    prior = TinyPrior(tmp_path / "run" / "final", object_name="mug_01")
    assert prior.category == "mug"
    assert not (tmp_path / "run" / "steps").exists()  # nothing kept without --keep-every


def test_train_prior_keep_every_keeps_loadable_weights_of_those_steps(tmp_path):
    """--keep-every 2 keeps steps 2 and 4 (the layout --model loads); step 4's are the final weights,
    step 2's differ from them; a K that is no multiple of --checkpoint-every is refused."""
    from apap_mi.cli import main
    from apap_mi.prior.tiny import load_tiny

    toy_renders(4).save(tmp_path / "d.npz")
    base = ["train-prior", "--data", str(tmp_path / "d.npz"), "--steps", "4", "--batch-size", "4",
            "--checkpoint-every", "2", "--image-size", "8", "--channels", "8,16", "--norm-groups", "4",
            "--head-dim", "8", "--no-progress"]
    assert main(base + ["--out", str(tmp_path / "run"), "--keep-every", "2"]) == 0
    kept = sorted(p.name for p in (tmp_path / "run" / "steps").iterdir())
    assert kept == ["000002", "000004"]
    final = load_tiny(tmp_path / "run" / "final")[1].state_dict()
    step4 = load_tiny(tmp_path / "run" / "steps" / "000004")[1].state_dict()
    step2 = load_tiny(tmp_path / "run" / "steps" / "000002")[1].state_dict()
    assert all(torch.equal(final[k], step4[k]) for k in final)
    assert any(not torch.equal(final[k], step2[k]) for k in final)
    meta = json.loads((tmp_path / "run" / "steps" / "000002" / "config.json").read_text())["training"]
    assert meta["step"] == 2 and meta["train_eval"] > 0  # the log record of that checkpoint
    assert main(base + ["--out", str(tmp_path / "bad"), "--keep-every", "3"]) == 2
    # --time-limit pauses after the first step past it, at a checkpoint that --resume finishes
    assert main(base + ["--out", str(tmp_path / "timed"), "--time-limit", "1e-9"]) == 0
    assert torch.load(tmp_path / "timed" / "checkpoint.pt", weights_only=False)["state"]["step"] == 1
    assert not (tmp_path / "timed" / "final").exists()
    assert main(base + ["--out", str(tmp_path / "timed"), "--resume"]) == 0
    assert (tmp_path / "timed" / "final" / "unet.safetensors").is_file()


# -- instance adaptation ---------------------------------------------------------------------------
def _fixed_loss(prior, images, masks, seed=11):
    """Denoising loss over fixed (t, eps, background) draws: comparable before and after finetuning."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        losses = [prior.denoising_loss(images + (1 - masks) * torch.rand(len(images), 3, 1, 1, generator=g), g)
                  for _ in range(16)]
    return float(torch.stack(losses).mean())


def test_seeded_finetune_gives_the_same_adapter_every_time():
    """peft draws LoRA's A from torch's global generator: a seeded finetune must not depend on it, so
    two seeded runs adapt identically whatever ran before. Negative controls: another seed; no seed."""
    from apap_mi.prior.lora import LoRATrainConfig, lora_state_dict

    data = toy_renders(2)
    images = torch.from_numpy(data.images[2:4]).permute(0, 3, 1, 2).float() / 255
    masks = torch.from_numpy(data.masks[2:4])[:, None].float() / 255

    def adapter(seed, draws):
        prior = TinyPrior.from_config(tiny_config(), seed=2, category="mug", lora=LoRATrainConfig(rank=4))
        torch.rand(draws)  # what ran before moved the global generator
        generator = None if seed is None else torch.Generator().manual_seed(seed)
        prior.finetune(images, masks, steps=3, generator=generator, progress=False)
        return lora_state_dict(prior.unet)

    a, b, c = adapter(0, 1), adapter(0, 2), adapter(5, 1)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    # unseeded, the adapter follows the global generator (what seeded runs are now protected from)
    d, e = adapter(None, 1), adapter(None, 2)
    assert any(not torch.equal(d[k], e[k]) for k in d)


def test_finetune_lowers_the_denoising_loss_and_adapter_round_trips(tmp_path):
    from apap_mi.prior.lora import LoRATrainConfig, lora_parameters

    lora = LoRATrainConfig(rank=4, learning_rate=1e-2)
    prior = TinyPrior.from_config(tiny_config(), seed=2, category="mug", lora=lora)
    data = toy_renders(2)
    images = torch.from_numpy(data.images[2:4]).permute(0, 3, 1, 2).float() / 255  # two "mug" renders
    masks = torch.from_numpy(data.masks[2:4])[:, None].float() / 255
    before = _fixed_loss(prior, images, masks)
    losses = prior.finetune(images, masks, steps=40, generator=torch.Generator().manual_seed(0), progress=False)
    after = _fixed_loss(prior, images, masks)
    assert len(losses) == 40 and after < 0.95 * before, (before, after)
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    names = [n for n, _ in prior.unet.named_parameters()]
    assert not any(p.requires_grad for p in prior.unet.parameters())  # frozen again for SDS
    assert len(lora_parameters(prior.unet)) > 0 and any("attentions" in n and "lora_A" in n for n in names)

    prior.save_adapter(tmp_path / "lora")
    saved = load_file(str(tmp_path / "lora" / "pytorch_lora_weights.safetensors"))
    assert saved and all(".lora_A." in k or ".lora_B." in k for k in saved)  # only LoRA tensors are saved
    base = TinyPrior.from_config(tiny_config(), seed=2, lora=lora)
    base.load_adapter(tmp_path / "lora")
    assert base.category == "mug"  # from metadata.json
    x, t, y = torch.randn(2, 3, 8, 8), torch.tensor([5, 700]), torch.tensor([1, 2])
    with torch.no_grad():
        torch.testing.assert_close(base.unet(x, t, class_labels=y).sample, prior.unet(x, t, class_labels=y).sample,
                                   rtol=0, atol=0)
        plain = TinyPrior.from_config(tiny_config(), seed=2).unet(x, t, class_labels=y).sample
    assert not torch.allclose(plain, prior.unet(x, t, class_labels=y).sample)  # the adapter changed the model
    with pytest.raises(ValueError, match="save_adapter"):
        prior.save(tmp_path / "base")


def test_resnet_scope_adapts_the_convolutions_fits_the_instance_closer_and_round_trips(tmp_path):
    """``lora_scope='attention+resnets'`` (SCOPE_TARGETS) puts LoRA on both convolutions of every ResNet
    block as well: with the same steps it lowers the denoising loss on the instance's renders further
    than the attention projections alone (the control), and its adapter loads back exactly."""
    from apap_mi.prior.lora import SCOPE_TARGETS, LoRATrainConfig

    data = toy_renders(2)
    images = torch.from_numpy(data.images[2:4]).permute(0, 3, 1, 2).float() / 255
    masks = torch.from_numpy(data.masks[2:4])[:, None].float() / 255
    after, priors = {}, {}
    for scope, targets in SCOPE_TARGETS.items():
        lora = LoRATrainConfig(rank=4, learning_rate=1e-2, target_modules=targets)
        prior = TinyPrior.from_config(tiny_config(), seed=2, category="mug", lora=lora)
        before = _fixed_loss(prior, images, masks)
        prior.finetune(images, masks, steps=40, generator=torch.Generator().manual_seed(0), progress=False)
        after[scope], priors[scope] = _fixed_loss(prior, images, masks) / before, prior
    names = [n for n, _ in priors["attention+resnets"].unet.named_parameters() if "lora_A" in n]
    assert any("resnets" in n and "conv1" in n for n in names) and any("resnets" in n and "conv2" in n for n in names)
    assert not any("resnets" in n for n, _ in priors["attention"].unet.named_parameters() if "lora_A" in n)
    assert after["attention+resnets"] < after["attention"] < 1, after

    priors["attention+resnets"].save_adapter(tmp_path / "lora")
    base = TinyPrior.from_config(tiny_config(), seed=2)
    base.load_adapter(tmp_path / "lora")
    x, t, y = torch.randn(2, 3, 8, 8), torch.tensor([5, 700]), torch.tensor([1, 2])
    with torch.no_grad():
        torch.testing.assert_close(base.unet(x, t, class_labels=y).sample,
                                   priors["attention+resnets"].unet(x, t, class_labels=y).sample, rtol=0, atol=0)


def test_denoising_error_leaves_the_adapter_out_unless_asked():
    """The gate's denoising error is the family's (adapter off: as the prior without it); ``adapted`` keeps
    the adapter on, which changes it (the control)."""
    prior = _prior_with_adapter(scope="attention+resnets")
    plain = TinyPrior.from_config(tiny_config(), seed=2, category="mug")
    images = torch.rand(3, 3, 8, 8, generator=torch.Generator().manual_seed(4))

    def err(p, **kw):
        return float(p.denoising_error(images, timesteps=6, generator=torch.Generator().manual_seed(5), **kw))

    assert err(prior) == pytest.approx(err(plain), rel=1e-6)
    assert abs(err(prior, adapted=True) - err(plain)) > 1e-3 * err(plain)


def test_merged_copy_computes_what_the_adapted_network_does_and_leaves_it_as_it_is():
    """merged_copy folds the LoRA into the base weights of a copy: the same predictions to float rounding,
    and no tie to the original (whose adapter stays unmerged: zeroing its B changes it, not the copy)."""
    from apap_mi.prior.lora import merged_copy

    prior = _prior_with_adapter(scope="attention+resnets")
    x, t, y = torch.randn(2, 3, 8, 8), torch.tensor([5, 700]), torch.tensor([1, 2])
    merged = merged_copy(prior.unet)
    with torch.no_grad():
        want = prior.unet(x, t, class_labels=y).sample
        torch.testing.assert_close(merged(x, t, class_labels=y).sample, want, rtol=0, atol=1e-6)
        for name, p in prior.unet.named_parameters():
            if "lora_B" in name:
                p.zero_()
        assert (prior.unet(x, t, class_labels=y).sample - want).abs().max() > 1e-3
        torch.testing.assert_close(merged(x, t, class_labels=y).sample, want, rtol=0, atol=1e-6)


# -- the shipped weights ----------------------------------------------------------------------------
def test_shipped_prior_loads_and_its_sds_gradient_reaches_the_image():
    prior = TinyPrior()
    assert default_weights_dir().joinpath("unet.safetensors").stat().st_size <= 20 * 2**20
    from apap_mi import synth

    assert set(prior.config.categories) <= set(synth.CATEGORIES)
    prior.set_category(prior.config.categories[0])
    images = torch.rand(1, 3, 2 * prior.image_size, 2 * prior.image_size, requires_grad=True)
    prior.sds_loss(images, generator=torch.Generator().manual_seed(0)).backward()
    assert torch.isfinite(images.grad).all() and images.grad.abs().sum() > 0


@pytest.mark.slow
def test_shipped_prior_denoises_heldout_renders_far_better_than_an_untrained_one():
    """Reference-seed renders (exact builds, never trained on): the trained loss is well below chance."""
    from apap_mi.prior.tiny import build_unet
    from apap_mi.prior.train_tiny import generate_renders, synth_renderer

    prior = TinyPrior()
    cats = prior.config.categories[:2]
    data = generate_renders(cats, [REFERENCE_SEEDS.start], synth_renderer(2 * prior.image_size, 4), prior.image_size,
                            progress=False)
    data = RenderSet(data.images, data.masks, np.array([prior.class_index(c) for c in np.array(cats)[data.labels]]),
                     data.seeds, data.views, data.kinds, prior.config.categories)
    ts = (100, 400, 700)
    trained = evaluate_loss(prior.unet, prior.alphas_cumprod, data, ts, len(data))
    untrained = evaluate_loss(build_unet(prior.config).eval(), prior.alphas_cumprod, data, ts, len(data))
    assert trained < 0.3 * untrained, (trained, untrained)


def test_the_prior_knows_only_objects_of_its_categories():
    """knows_object decides whether Alg. 1 runs the SecondStage on an object (DeformConfig.skip_unknown)."""
    horse = TinyPrior(object_name="horse")
    assert horse.category is None and not horse.knows_object  # the unconditional model
    table = TinyPrior(object_name="a wooden dining table")
    assert table.category == "table" and table.knows_object
