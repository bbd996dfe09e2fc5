"""The Stable Diffusion prior and the LoRA helpers, on tiny random-weight pipelines built in code."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
import torch.nn.functional as F

from apap_mi.prior import NoPrior, load_prior
from apap_mi.prior import lora as L
from apap_mi.prior.sd import DEFAULT_MODEL, ModelNotFoundError, StableDiffusionPrior, resolve_model
from experiments.tiny_sd import save_pipeline


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return save_pipeline(tmp_path_factory.mktemp("tiny") / "sd")


@pytest.fixture
def prior(tiny_dir):
    return StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair")


def _pipeline(tiny_dir):
    from diffusers import StableDiffusionPipeline

    pipe = StableDiffusionPipeline.from_pretrained(str(tiny_dir), safety_checker=None, requires_safety_checker=False)
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _renders(n: int = 2, size: int = 32):
    """n renders over black of a coloured disc at different places, and their masks."""
    y, x = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    images, masks = [], []
    for i in range(n):
        cx = -0.3 + 0.6 * i / max(n - 1, 1)
        m = ((x - cx) ** 2 + y**2 < 0.35).float()[None]
        images.append(m * torch.tensor([0.8, 0.3, 0.1]).view(3, 1, 1))
        masks.append(m)
    return torch.stack(images), torch.stack(masks)


def _unet_probe(unet, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(2, unet.config.in_channels, unet.config.sample_size, unet.config.sample_size, generator=g)
    e = torch.randn(2, 77, unet.config.cross_attention_dim, generator=g)
    with torch.no_grad():
        return unet(z, torch.tensor([100, 700]), encoder_hidden_states=e).sample


# ---------------------------------------------------------------------------------------------
# loading


def test_tiny_pipeline_loads_through_the_model_path(tiny_dir):
    prior = load_prior("sd", model=str(tiny_dir), object_name="chair", device="cpu")
    assert isinstance(prior, StableDiffusionPrior)
    # VAE with two blocks downsamples by 2; the UNet works at 16x16 latents -> 32x32 images
    assert prior.image_size == 2 * 16
    assert prior.prompt == "a photo of chair"
    assert prior.num_train_timesteps == 1000
    assert not any(p.requires_grad for p in prior.unet.parameters())


def test_hub_id_is_found_in_the_cache_under_hf_home(tiny_dir, tmp_path, monkeypatch):
    """The default-model route: an 'owner/name' id resolved offline from a Hugging Face cache layout."""
    sha = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hf" / "hub" / "models--someone--tiny-sd"
    shutil.copytree(tiny_dir, repo / "snapshots" / sha)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(sha)
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_model("someone/tiny-sd") == repo / "snapshots" / sha
    prior = load_prior("sd", model="someone/tiny-sd", object_name="chair")
    torch.testing.assert_close(_unet_probe(prior.unet), _unet_probe(_pipeline(tiny_dir).unet), rtol=0, atol=0)


def test_missing_model_directory_gives_the_clear_error(tmp_path):
    missing = tmp_path / "no-such-model"
    with pytest.raises(ModelNotFoundError) as info:
        load_prior("sd", model=str(missing), object_name="chair")
    text = str(info.value)
    assert str(missing) in text
    assert f"download {DEFAULT_MODEL}" in text and "huggingface-cli download" in text
    assert "--model PATH" in text
    (tmp_path / "not-a-pipeline").mkdir()
    with pytest.raises(ModelNotFoundError, match="model_index.json"):
        resolve_model(tmp_path / "not-a-pipeline")


def test_missing_hub_model_offline_names_the_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty-hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ModelNotFoundError) as info:
        load_prior("sd", object_name="chair")  # the default model
    text = str(info.value)
    assert str(tmp_path / "empty-hf" / "hub") in text and "HF_HUB_OFFLINE" in text
    assert DEFAULT_MODEL in text and "--model PATH" in text


def test_factory_names():
    assert isinstance(load_prior("none", device="cpu", model=None, object_name=None), NoPrior)
    with pytest.raises(ValueError, match="unknown prior"):
        load_prior("dalle")


def test_prompt_needs_an_object_name(tiny_dir):
    with pytest.raises(ValueError, match="object_name"):
        StableDiffusionPrior(_pipeline(tiny_dir))


# ---------------------------------------------------------------------------------------------
# SDS


def _reference_sds_image_gradient(pipe, images, prompt, seed, guidance=100.0, clip=2.0, size=32):
    """w(t)(eps_hat - eps) pulled back to the image by hand, with the draws in the documented order."""
    g = torch.Generator().manual_seed(seed)
    t = torch.randint(20, 980 + 1, (1,), generator=g)  # t ~ U[0.02 T, 0.98 T], T = 1000
    x = F.interpolate(images, (size, size), mode="bilinear", align_corners=False, antialias=True)
    z = pipe.vae.encode(2 * x - 1).latent_dist.sample(g) * pipe.vae.config.scaling_factor
    eps = torch.randn(z.shape, generator=g)
    ids = pipe.tokenizer(["", prompt], padding="max_length", max_length=77, truncation=True, return_tensors="pt").input_ids
    with torch.no_grad():
        emb = pipe.text_encoder(ids)[0]
        z_t = pipe.scheduler.add_noise(z.detach(), eps, t)
        eps_u, eps_c = pipe.unet(torch.cat([z_t, z_t]), t.repeat(2), encoder_hidden_states=emb).sample.chunk(2)
    eps_hat = eps_c + guidance * (eps_c - eps_u)
    alpha_bar = pipe.scheduler.alphas_cumprod[t]
    w_grad = torch.nan_to_num((1 - alpha_bar) * (eps_hat - eps)).clamp(-clip, clip)
    (image_grad,) = torch.autograd.grad(z, images, grad_outputs=w_grad / z.numel())
    return image_grad, w_grad


@pytest.mark.parametrize("seed, clip", [(0, 2.0), (3, 0.3)])
def test_sds_gradient_matches_direct_computation(tiny_dir, seed, clip):
    from apap_mi.prior import SDSConfig

    prior = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair", sds=SDSConfig(grad_clip=clip))
    torch.manual_seed(100)
    images = torch.rand(1, 3, 40, 40, requires_grad=True)  # resized 40 -> 32 with antialiasing
    loss = prior.sds_loss(images, torch.Generator().manual_seed(seed))
    (grad,) = torch.autograd.grad(loss, images)
    expected, w_grad = _reference_sds_image_gradient(_pipeline(tiny_dir), images, "a photo of chair", seed, clip=clip)
    if clip < 1:
        assert (w_grad.abs() < clip).any() and (w_grad.abs() == clip).any()  # both sides of the clamp
    assert grad.abs().max() > 0
    torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-10)
    # the surrogate's value is 0.5 mean(g^2)
    torch.testing.assert_close(loss.detach(), 0.5 * (w_grad**2).mean(), rtol=1e-5, atol=0)


def _splat(V: torch.Tensor) -> torch.Tensor:
    """A differentiable stand-in renderer: (V, 3) vertices -> (1, 3, 32, 32) Gaussian splats over black."""
    ys, xs = torch.meshgrid(torch.linspace(-0.6, 0.6, 32), torch.linspace(-0.6, 0.6, 32), indexing="ij")
    d2 = (xs[..., None] - V[:, 0].float()) ** 2 + (ys[..., None] - V[:, 1].float()) ** 2
    coverage = torch.exp(-d2 / 0.01).sum(-1).clamp(max=1.0)
    return (coverage * torch.tensor([0.9, 0.5, 0.2]).view(3, 1, 1))[None]


def test_sds_gradient_reaches_the_jacobians(prior):
    """J -> Poisson solve -> V -> image -> L_SDS: dL/dJ is non-zero and is (dI/dJ)^T dL/dI."""
    from apap_mi.geometry import PoissonSystem
    from conftest import grid_mesh

    mesh = grid_mesh(4)
    system = PoissonSystem(mesh.V, mesh.F, anchor_ids=[0])
    J = system.J0.clone().requires_grad_(True)
    image = _splat(system.solve(J))
    image.retain_grad()
    prior.sds_loss(image, torch.Generator().manual_seed(1)).backward()
    assert torch.isfinite(J.grad).all() and J.grad.abs().max() > 0
    J2 = system.J0.clone().requires_grad_(True)
    (chain,) = torch.autograd.grad(_splat(system.solve(J2)), J2, grad_outputs=image.grad)
    torch.testing.assert_close(J.grad, chain)


def test_float16_prior_runs_sds_and_lora(tiny_dir):
    prior = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair", dtype="float16")
    assert prior.dtype == torch.float16
    images = torch.rand(1, 3, 32, 32, requires_grad=True)
    prior.sds_loss(images, torch.Generator().manual_seed(0)).backward()
    assert images.grad.dtype == torch.float32 and torch.isfinite(images.grad).all() and images.grad.abs().max() > 0
    renders, masks = _renders(2)
    losses = prior.finetune(renders, masks, steps=2, generator=torch.Generator().manual_seed(0), progress=False)
    assert all(torch.isfinite(torch.tensor(losses)))
    assert {p.dtype for p in prior.unet.parameters() if p.requires_grad} == {torch.float32}  # LoRA kept in fp32


def test_dds_is_zero_at_its_reference_and_an_sds_difference_elsewhere(prior):
    """sds_variant 'dds' with the SD prior: the reference shares the posterior noise, t and eps, so an image
    scored against itself gets exactly zero gradient (plain SDS does not: negative control), and another
    reference gives a gradient that differs from plain SDS."""
    torch.manual_seed(100)
    images = torch.rand(1, 3, 40, 40)
    other = torch.rand(1, 3, 40, 40)

    def grad(reference=None):
        x = images.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(prior.sds_loss(x, torch.Generator().manual_seed(3), reference=reference), x)
        return g

    assert grad(images).abs().max() == 0
    plain, against_other = grad(), grad(other)
    assert plain.abs().max() > 0 and against_other.abs().max() > 0
    assert not torch.allclose(plain, against_other)
    with pytest.raises(ValueError, match="reference must have"):
        prior.sds_loss(images, reference=other[..., :8])


def test_sds_input_checks(prior):
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        prior.sds_loss(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="floating"):
        prior.sds_loss(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))


# ---------------------------------------------------------------------------------------------
# LoRA


def _attention_projections(unet) -> list[str]:
    def is_projection(name: str) -> bool:
        return name.rsplit(".", 1)[-1] in ("to_q", "to_k", "to_v") or name.endswith(".to_out.0")

    return [n for n, m in unet.named_modules() if isinstance(m, torch.nn.Linear) and is_projection(n)]


def test_only_lora_weights_are_trainable_and_saved(prior, tiny_dir, tmp_path):
    targets = _attention_projections(_pipeline(tiny_dir).unet)
    images, masks = _renders(1)
    prior.finetune(images, masks, steps=1, generator=torch.Generator().manual_seed(0), progress=False)
    trainable = {n for n, p in prior.unet.named_parameters() if p.requires_grad}
    assert trainable == {f"{m}.lora_{ab}.default.weight" for m in targets for ab in "AB"}
    assert not any(p.requires_grad for p in prior.vae.parameters())
    assert not any(p.requires_grad for p in prior.pipeline.text_encoder.parameters())
    assert all(p.dtype == torch.float32 for n, p in prior.unet.named_parameters() if p.requires_grad)
    prior.save_adapter(tmp_path / "lora")
    from safetensors.torch import load_file

    saved = load_file(tmp_path / "lora" / L.WEIGHTS_NAME)
    assert set(saved) == {f"unet.{m}.lora_{ab}.weight" for m in targets for ab in "AB"}
    assert all(v.shape[0] == 16 for k, v in saved.items() if ".lora_A." in k)  # rank 16
    assert json.loads((tmp_path / "lora" / "metadata.json").read_text()) == {
        "prompt": "a photo of sks chair", "special_token": "sks", "object_name": "chair"}


def _mean_denoising_loss(prior, images, masks, draws: int = 16) -> float:
    """The Sec. 3.2 loss on the training renders (fixed backgrounds, t and eps), averaged over draws."""
    from apap_mi.prior.base import composite

    _, cond = prior.text_embeddings(prior.prompt if prior.adapted else "a photo of sks chair")
    g = torch.Generator().manual_seed(1234)
    background = torch.rand(len(images), 3, generator=g)
    with torch.no_grad():
        z0 = prior.encode(composite(images, masks, background), g)
        losses = [L.denoising_loss(lambda z, t: prior.predict_noise(z, t, cond.expand(len(z), -1, -1)), z0,
                                   prior.alphas_cumprod, g) for _ in range(draws)]
    return float(torch.stack(losses).mean())


def test_lora_finetuning_lowers_the_denoising_loss(tiny_dir):
    from apap_mi.prior import LoRATrainConfig

    # a larger learning rate than the paper's 5e-4 so that 20 steps show a clear drop on a random model
    prior = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair", lora=LoRATrainConfig(learning_rate=1e-2))
    images, masks = _renders(2)
    before = _mean_denoising_loss(prior, images, masks)
    losses = prior.finetune(images, masks, steps=20, generator=torch.Generator().manual_seed(0), progress=False)
    after = _mean_denoising_loss(prior, images, masks)
    assert len(losses) == 20 and all(torch.isfinite(torch.tensor(losses)))
    assert prior.prompt == "a photo of sks chair"
    assert after < 0.9 * before, (before, after)


def test_save_load_gives_identical_unet_outputs(prior, tiny_dir, tmp_path):
    images, masks = _renders(2)
    prior.finetune(images, masks, steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    prior.save_adapter(tmp_path / "lora")
    fresh = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="something else")
    base_out = _unet_probe(fresh.unet)
    fresh.load_adapter(tmp_path / "lora")
    assert fresh.prompt == "a photo of sks chair" and fresh.object_name == "chair"
    torch.testing.assert_close(_unet_probe(fresh.unet), _unet_probe(prior.unet), rtol=0, atol=0)
    assert not torch.allclose(base_out, _unet_probe(fresh.unet))  # the adapter does change the model
    x = torch.rand(1, 3, 32, 32)
    torch.testing.assert_close(fresh.sds_loss(x, torch.Generator().manual_seed(5)),
                               prior.sds_loss(x, torch.Generator().manual_seed(5)), rtol=0, atol=0)


def test_diffusers_load_lora_weights_reads_our_directory(prior, tiny_dir, tmp_path):
    images, masks = _renders(1)
    prior.finetune(images, masks, steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    prior.save_adapter(tmp_path / "lora")
    pipe = _pipeline(tiny_dir)
    pipe.load_lora_weights(str(tmp_path / "lora"))
    torch.testing.assert_close(_unet_probe(pipe.unet), _unet_probe(prior.unet), rtol=1e-5, atol=1e-6)


def test_official_checkpoint_layout_loads(prior, tiny_dir, tmp_path):
    """Older diffusers attention-processor keys (the official APAP checkpoints) give the same model."""
    from safetensors.torch import load_file, save_file

    images, masks = _renders(1)
    prior.finetune(images, masks, steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    prior.save_adapter(tmp_path / "ours")
    legacy = {}
    for key, value in load_file(tmp_path / "ours" / L.WEIGHTS_NAME).items():
        module, rest = key.split(".lora_")
        head, proj = (module[: -len(".to_out.0")], "to_out") if module.endswith(".to_out.0") else module.rsplit(".", 1)
        legacy[f"{head}.processor.{proj}_lora.{'down' if rest.startswith('A') else 'up'}.weight"] = value
    (tmp_path / "official").mkdir()
    save_file(legacy, tmp_path / "official" / L.WEIGHTS_NAME)
    (tmp_path / "official" / "metadata.json").write_text(json.dumps(
        {"prompt": "a photo of sks fox_doll", "special_token": "sks", "object_name": "fox_doll", "data_dir": "/x"}))
    fresh = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair")
    fresh.load_adapter(tmp_path / "official")
    assert fresh.prompt == "a photo of sks fox_doll"
    torch.testing.assert_close(_unet_probe(fresh.unet), _unet_probe(prior.unet), rtol=0, atol=0)


def official_layout(prior, directory, object_name: str = "fox_doll"):
    """``prior``'s LoRA written as the released APAP checkpoints are: ``pytorch_lora_weights.bin`` (torch.save)
    with diffusers 0.19's attention-processor keys, and metadata.json as their batch script writes it."""
    from safetensors.torch import load_file

    ours = directory.parent / (directory.name + "_ours")
    prior.save_adapter(ours)
    legacy = {}
    for key, value in load_file(ours / L.WEIGHTS_NAME).items():
        module, rest = key.split(".lora_")
        head, proj = (module[: -len(".to_out.0")], "to_out") if module.endswith(".to_out.0") else module.rsplit(".", 1)
        legacy[f"{head}.processor.{proj}_lora.{'down' if rest.startswith('A') else 'up'}.weight"] = value
    directory.mkdir(parents=True)
    torch.save(legacy, directory / L.LEGACY_WEIGHTS_NAME)
    (directory / "metadata.json").write_text(json.dumps(
        {"prompt": f"a photo of sks {object_name}", "special_token": "sks", "object_name": object_name,
         "data_dir": "/data/apap_3d/processed/fox_doll/lora_train_imgs/0000"}, indent=4))
    return directory


def test_official_bin_checkpoint_loads_and_changes_sds(prior, tiny_dir, tmp_path):
    """The released layout (.bin + metadata.json) gives the trained model, the metadata's prompt, and an SDS
    gradient that differs from the base model's (the same draws: only the adapter differs)."""
    images, masks = _renders(1)
    prior.finetune(images, masks, steps=3, generator=torch.Generator().manual_seed(0), progress=False)
    folder = official_layout(prior, tmp_path / "fox_doll_0000")
    assert not (folder / L.WEIGHTS_NAME).exists()
    fresh = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair")
    base = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="fox_doll")
    fresh.load_adapter(folder)
    assert fresh.prompt == "a photo of sks fox_doll" and fresh.object_name == "fox_doll"
    torch.testing.assert_close(_unet_probe(fresh.unet), _unet_probe(prior.unet), rtol=0, atol=0)

    def sds_grad(p):
        x = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1)).requires_grad_()
        p.sds_loss(x, torch.Generator().manual_seed(5)).backward()
        return x.grad

    torch.testing.assert_close(sds_grad(base), sds_grad(base), rtol=0, atol=0)  # same draws, same gradient
    assert not torch.allclose(sds_grad(fresh), sds_grad(base))
    named = StableDiffusionPrior.from_pretrained(tiny_dir, object_name="chair")
    named.load_adapter(folder, object_name="red fox")  # a name the user gave wins over the metadata's
    assert named.prompt == "a photo of sks red fox"


def test_sds_gradient_maps_infinities_to_the_clip():
    """As the official code (torch.nan_to_num, then clamp): NaN -> 0, +inf -> +clip, -inf -> -clip."""
    from apap_mi.prior.base import sds_gradient

    eps_hat = torch.tensor([float("inf"), -float("inf"), float("nan"), 0.5, 100.0])
    g = sds_gradient(eps_hat, torch.zeros(5), torch.tensor(0.5), clip=2.0)
    assert g.tolist() == [2.0, -2.0, 0.0, 0.25, 2.0]


def test_lora_backgrounds_random_or_white():
    """The images LoRA trains on: renders composited over a random colour per image, or over white (the
    released code's pre-rendered images)."""
    images, masks = _renders(1, size=8)  # one image: every step's batch is that image
    seen = {}
    for background in ("random", "white"):
        net = torch.nn.Module()
        net.to_q = torch.nn.Linear(3, 3)
        L.inject_lora(net, rank=1, target_modules=("to_q",))
        encoded = []

        def encode(x):
            encoded.append(x.clone())
            return x

        def predict(z, t):
            return net.to_q(z.movedim(1, -1)).movedim(-1, 1)

        cfg = L.LoRATrainConfig(rank=1, background=background)
        L.finetune_lora(net, encode, predict, images, masks, torch.linspace(0.99, 0.01, 50), cfg, steps=2,
                        generator=torch.Generator().manual_seed(0), progress=False)
        seen[background] = torch.cat(encoded)
    outside = (masks == 0).expand(-1, 3, -1, -1).repeat(2, 1, 1, 1)  # two steps
    assert torch.all(seen["white"][outside] == 1.0)
    assert not torch.all(seen["random"][outside] == 1.0)
    inside = (masks == 1).expand(-1, 3, -1, -1).repeat(2, 1, 1, 1)
    torch.testing.assert_close(seen["white"][inside], seen["random"][inside])  # the object itself is the same
    with pytest.raises(ValueError, match="background"):
        L.LoRATrainConfig(background="black")


def test_lora_directory_errors(tmp_path, prior):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        prior.load_adapter(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="pytorch_lora_weights"):
        prior.load_adapter(tmp_path / "empty")


# ---------------------------------------------------------------------------------------------
# the generic helpers, on a pixel-space UNet2DModel (no text, no VAE)


def test_lora_helpers_on_a_pixel_space_unet(tmp_path):
    from diffusers import DDPMScheduler, UNet2DModel

    def make():
        torch.manual_seed(0)
        return UNet2DModel(sample_size=16, in_channels=3, out_channels=3, block_out_channels=(16, 32), layers_per_block=1,
                           down_block_types=("DownBlock2D", "AttnDownBlock2D"), up_block_types=("AttnUpBlock2D", "UpBlock2D"),
                           norm_num_groups=8, attention_head_dim=8)

    unet = make()
    L.inject_lora(unet, rank=4)
    assert {n.rsplit(".lora_", 1)[0] for n, p in unet.named_parameters() if p.requires_grad} == set(
        L.matching_modules(make(), L.LORA_TARGETS))
    images, masks = _renders(3, size=16)
    alphas = DDPMScheduler(num_train_timesteps=1000).alphas_cumprod
    cfg = L.LoRATrainConfig(rank=4, learning_rate=1e-2)
    losses = L.finetune_lora(unet, lambda x: 2 * x - 1, lambda z, t: unet(z, t).sample, images, masks, alphas, cfg,
                             steps=4, generator=torch.Generator().manual_seed(0), progress=False)
    assert len(losses) == 4
    L.save_lora(unet, tmp_path / "lora", L.LoRAMetadata(prompt=None, special_token=None, object_name="chair"))
    other = make()
    meta = L.load_lora(other, tmp_path / "lora")
    assert meta == L.LoRAMetadata(prompt=None, special_token=None, object_name="chair")
    z = torch.randn(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(other(z, torch.tensor([5, 900])).sample, unet(z, torch.tensor([5, 900])).sample,
                                   rtol=0, atol=0)


def test_noisy_sample_matches_the_scheduler():
    from diffusers import DDPMScheduler

    s = DDPMScheduler(num_train_timesteps=1000, beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    g = torch.Generator().manual_seed(0)
    z0, eps = torch.randn(3, 4, 8, 8, generator=g), torch.randn(3, 4, 8, 8, generator=g)
    t = torch.tensor([0, 500, 999])
    torch.testing.assert_close(L.noisy_sample(z0, eps, s.alphas_cumprod[t]), s.add_noise(z0, eps, t))


def test_batch_schedule_is_a_shuffled_loader():
    g = torch.Generator().manual_seed(0)
    assert [b.tolist() for b in L.batch_schedule(1, 2, 5, g)] == [[0]] * 5  # one 2D render: batches of one
    batches = L.batch_schedule(4, 2, 6, g)
    for epoch in range(3):
        assert sorted(batches[2 * epoch].tolist() + batches[2 * epoch + 1].tolist()) == [0, 1, 2, 3]
    assert [len(b) for b in L.batch_schedule(3, 2, 4, g)] == [2, 1, 2, 1]


def test_lora_step_lowers_the_loss_of_a_fixed_draw():
    """One AdamW step on a linear 'UNet' (LoRA on 'to_q') lowers the loss at the same (t, eps)."""

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.to_q = torch.nn.Linear(4, 4)

        def forward(self, z, t):
            return self.to_q(z.movedim(1, -1)).movedim(-1, 1)

    torch.manual_seed(0)
    net = Net()
    L.inject_lora(net, rank=2, target_modules=("to_q",))
    for p in L.lora_parameters(net):
        p.data.normal_(0, 0.3)
    z0 = torch.randn(2, 4, 3, 3)
    alphas = torch.linspace(0.99, 0.01, 50)
    opt = L.make_optimizer(L.lora_parameters(net), L.LoRATrainConfig(learning_rate=1e-2))
    first = L.lora_step(net, z0, alphas, opt, 1.0, torch.Generator().manual_seed(7))
    again = float(L.denoising_loss(net, z0, alphas, torch.Generator().manual_seed(7)).detach())
    assert again < first
    with pytest.raises(ValueError, match="already has LoRA"):
        L.inject_lora(net, rank=2, target_modules=("to_q",))
    with pytest.raises(ValueError, match="no nn.Linear"):
        L.inject_lora(Net(), rank=2, target_modules=("to_v",))
