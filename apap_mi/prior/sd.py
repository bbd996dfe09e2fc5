"""Stable Diffusion as the score-distillation prior of Alg. 1, with instance LoRA (Sec. 3.2).

The model is ``stabilityai/stable-diffusion-2-1-base`` (the paper's) or any local diffusers directory with
the same layout; it is looked up in the Hugging Face cache (``HF_HUB_CACHE``, else ``HF_HOME``/hub) and
downloaded only when ``HF_HUB_OFFLINE`` is not set. When it cannot be found, ``ModelNotFoundError`` says
where it looked and how to get it; there is no fallback to another prior.

SDS (Eqn. 6), with the official settings (``SDSConfig``):

    z   = E(resize_512(I) * 2 - 1) * scaling_factor          VAE posterior sample, differentiable in I
    z_t = sqrt(alpha_bar_t) z + sqrt(1 - alpha_bar_t) eps,   t ~ U[0.02 T, 0.98 T], eps ~ N(0, I)
    eps_hat = eps_c + s (eps_c - eps_u),                     s = 100, eps_u from the empty prompt
    g   = clamp(w(t) (eps_hat - eps), +-2),                  w(t) = 1 - alpha_bar_t, NaN -> 0, +-inf -> +-2
    L   = 0.5 mean((z - (z - g).detach())^2)                 so dL/dz = g / z.numel()

The mean reduction divides g by z.numel() = B * 4 * 64 * 64 at 512^2: that small factor is part of
what balances L_SDS against L_h at w_sds = 1, as in the official code (which used B = 1).

Instance LoRA: rank 16 on every attention projection of the UNet, trained with the denoising loss on
renders of the source over random background colours, prompt "a photo of sks {object}"
(:mod:`apap_mi.prior.lora`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
import torch.nn.functional as F

from apap_mi.errors import UserError
from apap_mi.prior.base import (
    Prior,
    SDSConfig,
    dds_gradient,
    guided_noise,
    sample_timestep,
    sds_gradient,
    sds_surrogate,
)
from apap_mi.prior.lora import (
    LoRAMetadata,
    LoRATrainConfig,
    finetune_lora,
    has_lora,
    inject_lora,
    load_lora,
    noisy_sample,
    save_lora,
)

DEFAULT_MODEL = "stabilityai/stable-diffusion-2-1-base"
SPECIAL_TOKEN = "sks"
"""The DreamBooth identifier of the instance in the LoRA prompt (official APAP default)."""


class ModelNotFoundError(UserError, FileNotFoundError):
    """The Stable Diffusion weights are not on this machine; the message says where we looked and what to do."""


# ---------------------------------------------------------------------------------------------
# finding the model


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache, read from the environment now: HF_HUB_CACHE, else HF_HOME/hub, else
    XDG_CACHE_HOME/huggingface/hub, else ~/.cache/huggingface/hub."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg).expanduser() / "huggingface" / "hub"


def hub_offline() -> bool:
    """True when HF_HUB_OFFLINE is set to 1/true/yes/on (read now, not at import)."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().upper() in ("1", "ON", "YES", "TRUE")


def _how_to_get(model: str) -> str:
    return (
        f"To get it, on a machine with internet run `hf download {model} --local-dir PATH` "
        f"(older huggingface_hub: `huggingface-cli download {model} --local-dir PATH`; without --local-dir "
        "the files go to the cache under HF_HOME), copy PATH here and pass `--model PATH`."
    )


def _looks_like_path(model: str) -> bool:
    """A hub id is 'owner/name'; anything else (absolute, ./, ~, deeper, backslashes) names a directory."""
    return (
        os.path.isabs(model)
        or model.startswith((".", "~"))
        or "\\" in model
        or model.count("/") != 1
    )


class _NoTorchvisionFallbackNotice(logging.Filter):
    """Drops transformers' notice that an image processor falls back to PIL without torchvision.

    SD 2.1's feature extractor is only loaded, never used by the SDS loss, so the notice (printed twice
    on every run) gives the user nothing to act on. Every other transformers message passes.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return "requires torchvision (not installed); falling back to" not in record.getMessage()


def _quiet_transformers() -> None:
    """Attach :class:`_NoTorchvisionFallbackNotice` to the logger that prints it (once per process)."""
    logger = logging.getLogger("transformers.utils.import_utils")
    if not any(isinstance(f, _NoTorchvisionFallbackNotice) for f in logger.filters):
        logger.addFilter(_NoTorchvisionFallbackNotice())


_quiet_transformers()  # before anything here imports diffusers' pipelines


def resolve_model(model: str | os.PathLike, cache_dir: str | os.PathLike | None = None, offline: bool | None = None) -> Path:
    """The local diffusers directory of ``model`` (a directory, or a hub id found in / fetched into the cache).

    Raises ModelNotFoundError when it is neither an existing directory nor available from the cache (or,
    when not offline, from the hub).
    """
    from diffusers import DiffusionPipeline

    name = str(model)
    path = Path(name).expanduser()
    if path.is_dir():
        if not (path / "model_index.json").is_file():
            raise ModelNotFoundError(
                f"{path} is a directory but not a diffusers pipeline (it has no model_index.json). "
                + _how_to_get(DEFAULT_MODEL)
            )
        return path
    if _looks_like_path(name):
        raise ModelNotFoundError(f"Stable Diffusion model directory {path} does not exist. " + _how_to_get(DEFAULT_MODEL))
    cache = Path(cache_dir).expanduser() if cache_dir is not None else hub_cache_dir()
    offline = hub_offline() if offline is None else offline
    try:
        return Path(DiffusionPipeline.download(name, cache_dir=str(cache), local_files_only=True))
    except OSError as exc:
        cached_error = exc
    if offline:
        raise ModelNotFoundError(
            f"Stable Diffusion model '{name}' is not in the Hugging Face cache {cache} and HF_HUB_OFFLINE is set, "
            f"so it was not downloaded. " + _how_to_get(name)
        ) from cached_error
    try:
        return Path(DiffusionPipeline.download(name, cache_dir=str(cache)))
    except OSError as exc:
        raise ModelNotFoundError(
            f"Stable Diffusion model '{name}' is not in the Hugging Face cache {cache} and downloading it failed "
            f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]}). " + _how_to_get(name)
        ) from exc


def instance_prompt(object_name: str, special_token: str | None) -> str:
    """'a photo of {object}', or 'a photo of {token} {object}' for the LoRA-adapted model (official prompts)."""
    return f"a photo of {special_token} {object_name}" if special_token else f"a photo of {object_name}"


# ---------------------------------------------------------------------------------------------
# the prior


class StableDiffusionPrior(Prior):
    """L_SDS from a diffusers StableDiffusionPipeline (see the module docstring for the formulas).

    Build it with :meth:`from_pretrained` (a model id or directory) or from a pipeline already in memory.
    Parameters: ``object_name`` fills the prompt; ``prompt`` replaces the prompt outright (then the
    LoRA prompt is the same text); ``sds`` and ``lora`` hold the official settings; ``resolution`` is the
    side images are resized to (None -> the UNet's sample size times the VAE factor: 512 for SD 2.1-base).
    The device and dtype are the pipeline's.
    """

    name = "sd"
    supports_reference = True

    def __init__(
        self,
        pipeline,
        *,
        object_name: str | None = None,
        prompt: str | None = None,
        sds: SDSConfig | None = None,
        lora: LoRATrainConfig | None = None,
        resolution: int | None = None,
        special_token: str = SPECIAL_TOKEN,
    ) -> None:
        from diffusers import DDPMScheduler

        if object_name is None and prompt is None:
            raise ValueError(
                "the Stable Diffusion prior needs the object's name for its prompt 'a photo of {object}': "
                "pass object_name (the mesh's metadata.json 'object_name', or --object NAME) or prompt"
            )
        self.pipeline = pipeline
        self.unet = pipeline.unet
        self.vae = pipeline.vae
        self.unet.requires_grad_(False)
        self.vae.requires_grad_(False)
        pipeline.text_encoder.requires_grad_(False)
        self.sds = sds if sds is not None else SDSConfig()
        self.lora = lora if lora is not None else LoRATrainConfig()
        self.object_name = object_name
        self.special_token = special_token
        self._fixed_prompt = prompt
        # the training schedule (the pipeline's sampler may differ, its betas are the same)
        schedule = DDPMScheduler.from_config(pipeline.scheduler.config)
        if schedule.config.prediction_type != "epsilon":
            raise ValueError(
                f"this model predicts '{schedule.config.prediction_type}', SDS here needs an epsilon-prediction model "
                f"such as {DEFAULT_MODEL}"
            )
        self.num_train_timesteps = int(schedule.config.num_train_timesteps)
        self.alphas_cumprod = schedule.alphas_cumprod.to(self.device, torch.float32)
        self.image_size = resolution if resolution is not None else pipeline.vae_scale_factor * self.unet.config.sample_size
        self._embeddings: dict[str, torch.Tensor] = {}

    @classmethod
    def from_pretrained(
        cls,
        model: str | os.PathLike | None = None,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | str = torch.float32,
        cache_dir: str | os.PathLike | None = None,
        **kwargs,
    ) -> "StableDiffusionPrior":
        """Load ``model`` (None -> stabilityai/stable-diffusion-2-1-base) onto ``device`` in ``dtype``.

        ``dtype`` float16 is meant for CUDA. Other keyword arguments go to the constructor.
        """
        from diffusers import StableDiffusionPipeline

        dtype = _as_dtype(dtype)
        directory = resolve_model(model if model is not None else DEFAULT_MODEL, cache_dir=cache_dir)
        pipeline = StableDiffusionPipeline.from_pretrained(
            str(directory), safety_checker=None, requires_safety_checker=False, local_files_only=True
        )
        pipeline.set_progress_bar_config(disable=True)
        pipeline.to(device)
        if dtype != torch.float32:
            # converted after loading: the load-time dtype keyword changed across diffusers versions
            pipeline.to(dtype=dtype)
        return cls(pipeline, **kwargs)

    # -- state ----------------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.unet.device

    @property
    def dtype(self) -> torch.dtype:
        return self.unet.dtype

    @property
    def adapted(self) -> bool:
        """True once LoRA was trained or loaded."""
        return has_lora(self.unet)

    @property
    def prompt(self) -> str:
        """The prompt SDS is conditioned on (the instance prompt once LoRA is in place)."""
        if self._fixed_prompt is not None:
            return self._fixed_prompt
        return instance_prompt(self.object_name, self.special_token if self.adapted else None)

    def text_embeddings(self, prompt: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(unconditional, conditional) CLIP embeddings (1, 77, D) of '' and ``prompt``, computed once."""
        if prompt not in self._embeddings:
            with torch.no_grad():
                cond, uncond = self.pipeline.encode_prompt(
                    prompt, self.device, num_images_per_prompt=1, do_classifier_free_guidance=True, negative_prompt=""
                )
            self._embeddings = {prompt: torch.stack([uncond, cond])}
        uncond, cond = self._embeddings[prompt]
        return uncond, cond

    # -- the pieces of SDS ----------------------------------------------------------------

    def resize(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 3, R, R), bilinear with antialiasing (as the official code), R = image_size."""
        if images.shape[-2:] == (self.image_size, self.image_size):
            return images
        return F.interpolate(images, (self.image_size, self.image_size), mode="bilinear", align_corners=False, antialias=True)

    def encode(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """z = E(2 x - 1) * scaling_factor, a posterior sample (B, 4, R/8, R/8) float32, differentiable in x."""
        posterior = self.vae.encode((images * 2.0 - 1.0).to(self.dtype)).latent_dist
        return (posterior.sample(generator) * self.vae.config.scaling_factor).float()

    def encode_pair(self, images: torch.Tensor, reference: torch.Tensor,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """(2B, 4, R/8, R/8): :meth:`encode` of ``images`` and then of ``reference`` in one VAE call, both
        posterior samples drawn with the same noise (so equal images give equal latents)."""
        from diffusers.utils.torch_utils import randn_tensor

        B = images.shape[0]
        posterior = self.vae.encode((torch.cat([images, reference]) * 2.0 - 1.0).to(self.dtype)).latent_dist
        noise = randn_tensor(posterior.mean[:B].shape, generator=generator, device=self.device, dtype=posterior.mean.dtype)
        sample = posterior.mean + posterior.std * torch.cat([noise, noise])
        return (sample * self.vae.config.scaling_factor).float()

    def predict_noise(self, z_t: torch.Tensor, t: torch.Tensor, embeddings: torch.Tensor) -> torch.Tensor:
        """eps_hat(z_t; y, t) of the UNet (with LoRA if present), float32; embeddings (b, 77, D)."""
        return self.unet(z_t.to(self.dtype), t, encoder_hidden_states=embeddings.to(self.dtype)).sample.float()

    # -- Prior interface --------------------------------------------------------------------

    def sds_loss(self, images: torch.Tensor, generator: torch.Generator | None = None,
                 progress: float = 0.0, reference: torch.Tensor | None = None) -> torch.Tensor:
        """Scalar L_SDS of (B, 3, H, W) images in [0, 1]; d/dimages is the SDS gradient through the VAE.

        Random draws, in this order: t (``sample_timestep``), the VAE posterior sample, eps. With
        ``reference`` (images of the same shape), it is encoded with the same posterior noise
        (:meth:`encode_pair`), noised with the same t and eps, and the gradient is the delta denoising
        score (:func:`apap_mi.prior.base.dds_gradient`).
        """
        from diffusers.utils.torch_utils import randn_tensor

        self._check_images(images)
        B = images.shape[0]
        t = sample_timestep(self.num_train_timesteps, self.sds, generator, progress)
        if reference is None:
            z_all = self.encode(self.resize(images), generator)
        else:
            if reference.shape != images.shape:
                raise ValueError(f"reference must have the images' shape {tuple(images.shape)}, got {tuple(reference.shape)}")
            z_all = self.encode_pair(self.resize(images), self.resize(reference.detach().to(images)), generator)
        z = z_all[:B]
        eps = randn_tensor(z.shape, generator=generator, device=self.device, dtype=z.dtype)
        alpha_bar_t = self.alphas_cumprod[t]
        uncond, cond = self.text_embeddings(self.prompt)
        with torch.no_grad():
            z_t = noisy_sample(z_all.detach(), eps.repeat(len(z_all) // B, 1, 1, 1), alpha_bar_t.expand(len(z_all)))
            n = len(z_t)
            embeddings = torch.cat([uncond.expand(n, -1, -1), cond.expand(n, -1, -1)])
            steps = torch.full((2 * n,), t, dtype=torch.long, device=self.device)
            eps_u, eps_c = self.predict_noise(torch.cat([z_t, z_t]), steps, embeddings).chunk(2)
            eps_hat = guided_noise(eps_c, eps_u, self.sds.guidance_scale)
            if reference is None:
                g = sds_gradient(eps_hat, eps, alpha_bar_t, self.sds.grad_clip)
            else:
                g = dds_gradient(eps_hat[:B], eps_hat[B:], alpha_bar_t, self.sds.grad_clip)
        return sds_surrogate(z, g)

    def finetune(
        self,
        images: torch.Tensor,
        masks: torch.Tensor,
        steps: int,
        generator: torch.Generator | None = None,
        progress: bool = True,
    ) -> list[float]:
        """Instance LoRA (Sec. 3.2) on renders (N, 3, H, W) over black with masks (N, 1, H, W); losses per step.

        Injects rank-``lora.rank`` LoRA on the first call; later calls continue training it.
        """
        self._check_images(images)
        if not self.adapted:
            inject_lora(self.unet, self.lora.rank, self.lora.target_modules, self.lora.alpha, generator=generator)
        _, cond = self.text_embeddings(self.prompt)

        def encode(x: torch.Tensor) -> torch.Tensor:
            return self.encode(self.resize(x), generator)

        def predict(z_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.predict_noise(z_t, t, cond.expand(z_t.shape[0], -1, -1))

        return finetune_lora(self.unet, encode, predict, images, masks.to(images.dtype), self.alphas_cumprod,
                             self.lora, steps, generator, progress)

    def save_adapter(self, directory: str | Path) -> None:
        """The LoRA in the diffusers layout (``pipeline.load_lora_weights(directory)`` reads it) + metadata.json."""
        meta = LoRAMetadata(prompt=self.prompt, special_token=self.special_token, object_name=self.object_name)
        save_lora(self.unet, directory, meta)

    def load_adapter(self, directory: str | Path, object_name: str | None = None) -> None:
        """Load a LoRA directory (ours, or the official APAP / diffusers DreamBooth-LoRA layout).

        Its metadata.json, when present, sets the prompt, special token and object name (unless this prior
        was given a fixed prompt), as the official code builds its prompt from it. ``object_name``, when
        given, names the object instead: the prompt is then "a photo of {token} {object_name}".
        """
        meta = load_lora(self.unet, directory)
        if meta is not None and self._fixed_prompt is None:
            if meta.special_token is not None:
                self.special_token = meta.special_token
            if meta.object_name is not None:
                self.object_name = meta.object_name
            if object_name is None and meta.prompt is not None and meta.prompt != self.prompt:
                self._fixed_prompt = meta.prompt
        if object_name is not None and self._fixed_prompt is None:
            self.object_name = object_name

    # -- checks ---------------------------------------------------------------------------

    def _check_images(self, images: torch.Tensor) -> None:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W) in [0, 1], got shape {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"images must be floating point in [0, 1], got {images.dtype}")
        if images.device != self.device:
            raise ValueError(f"images are on {images.device}, the prior on {self.device}: move them with .to({str(self.device)!r})")


def _as_dtype(dtype: torch.dtype | str) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        return dtype
    names = {"float32": torch.float32, "fp32": torch.float32, "float16": torch.float16, "fp16": torch.float16,
             "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}
    if dtype not in names:
        raise ValueError(f"dtype must be one of {sorted(names)} or a torch.dtype, got {dtype!r}")
    return names[dtype]


__all__ = [
    "DEFAULT_MODEL",
    "ModelNotFoundError",
    "StableDiffusionPrior",
    "hub_cache_dir",
    "hub_offline",
    "instance_prompt",
    "resolve_model",
]
