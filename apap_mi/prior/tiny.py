"""The embedded prior: a small class-conditional pixel-space DDPM trained on APAP-Synth renders.

A prior that runs on a CPU without a download, in place of the paper's (Stable Diffusion 2.1). It
ships with the package (``apap_mi/data/tiny_prior/``), works directly on RGB pixels at ``image_size``
(48 by default), and is conditioned on the object category through a class embedding; the extra last
class is the null class used for classifier-free guidance, as the empty prompt is for SD. Its training,
held-out losses and cost per SDS step are reported in ``experiments/results/prior_report.md``.

SDS follows the paper's formula (Eqn. 6 with CFG, DreamFusion's w(t), the official clamp) through the
shared helpers of :mod:`apap_mi.prior.base`; only the model and the image space differ from SD:
``x0 = 2 * image - 1`` replaces the VAE latent.
"""

from __future__ import annotations

import contextlib
import json
import re
import warnings
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch
import torch.nn.functional as F_nn
from diffusers import DDIMScheduler, DDPMScheduler, UNet2DModel
from safetensors.torch import load_file, save_file

from apap_mi.prior import lora as lora_lib
from apap_mi.prior.lora import LoRAMetadata, LoRATrainConfig
from apap_mi.prior.tiny_config import TinyPriorConfig
from apap_mi.prior.base import (
    Prior,
    SDSConfig,
    dds_gradient,
    ddim_timesteps,
    guided_noise,
    implied_noise,
    sample_timestep,
    sds_gradient,
    sds_surrogate,
    timestep_range,
)

WEIGHTS_FILE = "unet.safetensors"
CONFIG_FILE = "config.json"
FORMAT_VERSION = 1


@dataclass
class TinySDSConfig(SDSConfig):
    """SDS settings of the embedded prior: the paper's form, with a guidance scale chosen for this model.

    s is in the official form eps_c + s (eps_c - eps_u), i.e. standard CFG weight 1 + s. SD's s = 100
    makes up for text conditioning that is weak against its broad image distribution; this model's
    class embedding separates its categories directly, so it takes a much smaller s. The samples and
    SDS gradient statistics per s that chose it are in ``experiments/results/prior_report.md``
    (``prior_samples_guidance.png``).
    """

    guidance_scale: float = 3.0
    """s for the embedded prior (see the class docstring); :meth:`TinyPrior.sample` uses it too."""


def default_weights_dir() -> Path:
    """The directory of the weights shipped inside the package."""
    return Path(str(resources.files("apap_mi") / "data" / "tiny_prior"))


def build_unet(config: TinyPriorConfig, seed: int = 0) -> UNet2DModel:
    """A freshly initialised UNet for ``config`` (seeded, so tests and training starts are reproducible)."""
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        return UNet2DModel(**config.unet_kwargs())
    finally:
        torch.random.set_rng_state(state)


def build_scheduler(config: TinyPriorConfig) -> DDPMScheduler:
    return DDPMScheduler(num_train_timesteps=config.num_train_timesteps, beta_schedule=config.beta_schedule)


def frozen_trace(unet: UNet2DModel, x_t: torch.Tensor, t: torch.Tensor, labels: torch.Tensor):
    """``unet(x_t, t, class_labels=labels).sample`` as a frozen TorchScript graph for inputs of these
    shapes: the weights (and any LoRA) become constants of the graph (sharing their storage), and the
    per-module Python of diffusers and peft is gone. It computes the same numbers as the module
    (``tests/test_prior_tiny.py``); in a 2D SecondStage the denoiser took 0.75 to 0.86 of its time
    (``experiments/results/bench_deform_trace.md``). None where this torch cannot trace or freeze it
    (the caller then keeps the module)."""

    class _Call(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x, tt, y):
            return self.net(x, tt, class_labels=y).sample

    try:
        with warnings.catch_warnings(), torch.no_grad():
            # torch 2.13 marks torch.jit deprecated; the tracer warns about diffusers' shape asserts,
            # which hold for the fixed shapes a trace is made for
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            graph = torch.jit.trace(_Call(unet).eval(), (x_t, t, labels), check_trace=False)
            return torch.jit.freeze(graph)
    except (AttributeError, RuntimeError):
        return None


def to_model_space(images: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3, H, W) images in [0, 1] -> (B, 3, size, size) in [-1, 1], antialiased resize (differentiable)."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
    if images.shape[-2:] != (size, size):
        images = F_nn.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return images * 2.0 - 1.0


def add_noise(x0: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps, with alpha_bar (B,) broadcast over pixels."""
    a = alpha_bar.view(-1, 1, 1, 1)
    return a.sqrt() * x0 + (1.0 - a).sqrt() * eps


class TinyPrior(Prior):
    """The embedded class-conditional DDPM as an SDS prior.

    ``TinyPrior()`` loads the weights shipped with the package; ``model`` is another directory in the
    same layout (``train-prior``'s ``final/``), as ``--model`` is for the SD prior. ``category`` picks the class the SDS
    conditions on (one of ``config.categories``, else a ValueError); ``None`` uses the null class
    alone (no guidance). ``object_name`` is the lenient alternative for mesh metadata: it selects the
    category the name mentions (:func:`match_category`) and the null class when it names none.
    Call :meth:`set_category` to change it. Weights are frozen; instance adaptation adds LoRA layers
    on the attention projections (``lora`` settings, the SD prior's defaults unless given).
    """

    name = "tiny"

    batched_draws = True

    supports_reference = True

    supports_denoise_steps = True

    def __init__(
        self,
        model: str | Path | None = None,
        category: str | None = None,
        sds: SDSConfig | None = None,
        device: str | torch.device = "cpu",
        object_name: str | None = None,
        lora: LoRATrainConfig | None = None,
    ) -> None:
        config, unet = load_tiny(Path(model) if model is not None else default_weights_dir())
        if category is None and object_name is not None:
            category = match_category(object_name, config.categories)
        self._setup(config, unet, category, sds, device, lora)

    @classmethod
    def from_config(
        cls,
        config: TinyPriorConfig,
        seed: int = 0,
        category: str | None = None,
        sds: SDSConfig | None = None,
        device: str | torch.device = "cpu",
        lora: LoRATrainConfig | None = None,
    ) -> "TinyPrior":
        """An untrained prior with seeded random weights (for tests and as the start of training)."""
        self = cls.__new__(cls)
        self._setup(config, build_unet(config, seed), category, sds, device, lora)
        return self

    def _setup(self, config, unet, category, sds, device, lora=None) -> None:
        self.config = config
        self.device = torch.device(device)
        # channels_last: oneDNN's convolutions run faster on it on a CPU (experiments/results/bench_embedded_unet.md)
        self.unet = unet.to(self.device, memory_format=torch.channels_last).eval()
        self.unet.requires_grad_(False)
        self.scheduler = build_scheduler(config)
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.sds = sds if sds is not None else TinySDSConfig()
        self.lora = lora if lora is not None else LoRATrainConfig()
        self.image_size = config.image_size
        self.category: str | None = None
        self.set_category(category)
        self._traces: dict | None = None  # input shape -> frozen graph, inside fixed_weights() only
        self._merged: UNet2DModel | None = None  # what the graphs are made of, inside fixed_weights() only

    # -- classes -------------------------------------------------------------------------------------
    def class_index(self, category: str | None) -> int:
        """Class index of a category name (case-insensitive); None -> the null class."""
        if category is None:
            return self.config.null_class
        key = category.strip().lower()
        names = [c.lower() for c in self.config.categories]
        if key not in names:
            raise ValueError(
                f"the embedded prior knows no category {category!r}; it was trained on {list(self.config.categories)}. "
                f"Pass one of these (e.g. --object {self.config.categories[0]}), or category=None for the "
                f"unconditional prior"
            )
        return names.index(key)

    @property
    def knows_object(self) -> bool:
        """True when SDS is conditioned on one of the categories (not the unconditional null class)."""
        return self.category is not None

    def set_category(self, category: str | None) -> None:
        self._label = self.class_index(category)
        self.category = None if category is None else self.config.categories[self._label]

    # -- the model -----------------------------------------------------------------------------------
    def predict_noise(self, x_t: torch.Tensor, t, label: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(eps_cond, eps_uncond) for x_t (B,3,S,S) at timestep t (an int, or (B,) per image); one UNet
        call on the doubled batch."""
        B = x_t.shape[0]
        t = torch.as_tensor(t, device=self.device, dtype=torch.long).expand(B)
        labels = torch.tensor([label] * B + [self.config.null_class] * B, device=self.device)
        eps = self._unet(torch.cat([x_t, x_t]), torch.cat([t, t]), labels, traced=True)
        return eps[:B], eps[B:]

    def _unet(self, x_t: torch.Tensor, t: torch.Tensor, labels: torch.Tensor, traced: bool = False) -> torch.Tensor:
        """The UNet's noise prediction, with x_t in the weights' memory format (channels_last). With
        ``traced``, inside :meth:`fixed_weights` and unless x_t asks for gradients, a frozen graph of the
        network for this input shape (:func:`frozen_trace`, made at the shape's first call) computes it."""
        x_t = x_t.contiguous(memory_format=torch.channels_last)
        if traced and self._traces is not None and not (torch.is_grad_enabled() and x_t.requires_grad):
            key = (tuple(x_t.shape), x_t.dtype, x_t.device)
            if key not in self._traces:
                if self._merged is None:  # the adapter folded into the weights, once per block
                    self._merged = lora_lib.merged_copy(self.unet) if lora_lib.has_lora(self.unet) else self.unet
                self._traces[key] = frozen_trace(self._merged, x_t, t, labels)
            graph = self._traces[key]
            if graph is not None:
                return graph(x_t, t, labels)
        return self.unet(x_t, t, class_labels=labels).sample

    @contextlib.contextmanager
    def fixed_weights(self):
        """Within the block, SDS's noise predictions (:meth:`predict_noise` of inputs that ask for no
        gradient) run a frozen TorchScript graph of the UNet with its adapter folded into the weights
        (:func:`apap_mi.prior.lora.merged_copy`, then :func:`frozen_trace`), one per input shape, made at
        that shape's first call (about a second): the same numbers up to float rounding, faster (an
        adapter on many layers then costs nothing per call). A
        graph is made for the weights of that moment (freezing may fold some into constants), so
        :meth:`finetune` and :meth:`load_adapter` are refused inside the block; the graphs are dropped
        when it ends. The gate's denoising error (adapters off) and sampling keep the module."""
        if self._traces is not None:  # nested: the outer block owns the graphs
            yield self
            return
        self._traces = {}
        try:
            yield self
        finally:
            self._traces = self._merged = None

    def _check_weights_may_change(self, what: str) -> None:
        if self._traces is not None:
            raise RuntimeError(f"TinyPrior.{what}() inside fixed_weights(): its frozen graphs were made for the "
                               "weights as they are; call it before or after the block")

    def sds_loss(self, images: torch.Tensor, generator: torch.Generator | None = None,
                 progress: float = 0.0, reference: torch.Tensor | None = None) -> torch.Tensor:
        """SDS (Eqn. 6): grad = w(t) (eps_hat(x_t; y, t) - eps), w(t) = 1 - alpha_bar_t, clamped.

        images: (B, 3, H, W) in [0, 1] on the prior's device, resized to image_size. Returns the
        surrogate loss whose gradient w.r.t. x0 = 2 image - 1 is grad / x0.numel() (see sds_surrogate).
        With ``sds.draws`` = K > 1, grad is the mean over K independent (t, eps) draws, evaluated in one
        batched UNet call (random draws in this order: the K timesteps, then the noise of all draws).
        With ``reference`` (images of the same shape), the same draws noise it too and grad is the delta
        denoising score w(t) (eps_hat(x_t) - eps_hat(x_t^ref)) (:func:`apap_mi.prior.base.dds_gradient`),
        with both predictions in the same batched call. With ``sds.denoise_steps`` = k > 1, eps_hat is the
        noise implied by a k-step DDIM denoising of x_t (:meth:`denoised_noise`), for both images.
        """
        x0 = to_model_space(images.to(self.device, torch.float32), self.image_size)
        if reference is not None and reference.shape != images.shape:
            raise ValueError(f"reference must have the images' shape {tuple(images.shape)}, got {tuple(reference.shape)}")
        K, B = self.sds.draws, x0.shape[0]
        ts = [sample_timestep(self.config.num_train_timesteps, self.sds, generator, progress) for _ in range(K)]
        eps = torch.randn((K * B, *x0.shape[1:]), generator=generator, device="cpu").to(self.device)
        t = torch.tensor(ts, device=self.device).repeat_interleave(B)
        alpha_bar = self.alphas_cumprod[t]
        with torch.no_grad():
            x_t = add_noise(x0.detach().repeat(K, 1, 1, 1), eps, alpha_bar)
            if reference is None:
                eps_hat = self.denoised_noise(x_t, t)
                grad = sds_gradient(eps_hat, eps, alpha_bar.view(-1, 1, 1, 1), self.sds.grad_clip)
            else:
                x0_ref = to_model_space(reference.to(self.device, torch.float32), self.image_size)
                x_t_ref = add_noise(x0_ref.repeat(K, 1, 1, 1), eps, alpha_bar)
                eps_hat, eps_hat_ref = self.denoised_noise(torch.cat([x_t, x_t_ref]), torch.cat([t, t])).chunk(2)
                grad = dds_gradient(eps_hat, eps_hat_ref, alpha_bar.view(-1, 1, 1, 1), self.sds.grad_clip)
            grad = grad.view(K, *x0.shape).mean(dim=0)
        return sds_surrogate(x0, grad)

    def denoised_noise(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The guided noise prediction of x_t at timesteps t (B,) that the gradient uses: with
        ``sds.denoise_steps`` = 1 the network's own (:meth:`_guided`); with k > 1 the noise implied by k
        deterministic DDIM steps from x_t to x0_hat (:func:`apap_mi.prior.base.implied_noise`), each guided as
        SDS, at the timesteps :func:`apap_mi.prior.base.ddim_timesteps`."""
        k = self.sds.denoise_steps
        if k < 1:
            raise ValueError(f"sds.denoise_steps must be at least 1, got {k}")
        if k == 1:
            return self._guided(x_t, t)
        return implied_noise(x_t, self.ddim_denoise(x_t, t, k), self.alphas_cumprod[t])

    def ddim_denoise(self, x_t: torch.Tensor, t: torch.Tensor, steps: int) -> torch.Tensor:
        """x0_hat of x_t at timesteps t (B,) after ``steps`` deterministic DDIM steps (eta 0), each guided as SDS
        (:meth:`_guided`), at the timesteps :func:`apap_mi.prior.base.ddim_timesteps` (SDEdit's denoising)."""
        x = x_t
        timesteps = ddim_timesteps(t, steps)
        for j, tj in enumerate(timesteps):
            a = self.alphas_cumprod[tj].view(-1, 1, 1, 1)
            e = self._guided(x, tj)
            x0_hat = (x - (1.0 - a).sqrt() * e) / a.sqrt()
            if j + 1 < steps:
                a_next = self.alphas_cumprod[timesteps[j + 1]].view(-1, 1, 1, 1)
                x = a_next.sqrt() * x0_hat + (1.0 - a_next).sqrt() * e
        return x0_hat

    def _guided(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The guided noise prediction of SDS (CFG with the category; the null class alone without one)."""
        eps_c, eps_u = self.predict_noise(x_t, t, self._label)
        return guided_noise(eps_c, eps_u, self.sds.guidance_scale) if self._label != self.config.null_class else eps_u

    def denoising_loss(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoising loss (Sec. 3.2, Eqn. 7) of (B, 3, H, W) images in [0, 1] under the current category.

        One (t, eps) draw per image, as :func:`apap_mi.prior.lora.denoising_loss` (the LoRA objective).
        """
        x0 = to_model_space(images.to(self.device, torch.float32), self.image_size)
        return lora_lib.denoising_loss(self._predict_for_label, x0, self.alphas_cumprod, generator)

    def denoising_error(self, images: torch.Tensor, timesteps: int = 24,
                        generator: torch.Generator | None = None, adapted: bool = False) -> torch.Tensor:
        """How unlikely the family model finds (B, 3, H, W) images in [0, 1]: the mean squared error of its
        class-conditional noise prediction, ||eps_theta(x_t; y, t) - eps||^2, over ``timesteps`` evenly
        spaced t in the SDS range (``sds.t_min``, ``sds.t_max``) and one eps per image and t (drawn from
        ``generator`` after whatever it has already given). The denoising term of the diffusion ELBO, without
        any instance adapter (the family's judgement, not the source's; ``adapted`` keeps the adapter on:
        the adapted prior's judgement, ``experiments/lora_fit.py``). With the same generator state for two
        images, the difference of their errors has little noise (common random numbers)."""
        x0 = to_model_space(images.to(self.device, torch.float32), self.image_size)
        T = self.config.num_train_timesteps
        lo, hi = timestep_range(self.sds)
        t = torch.linspace(lo * T, hi * T, timesteps).long().clamp(0, T - 1).repeat_interleave(len(x0))
        x0 = x0.repeat(timesteps, 1, 1, 1)
        eps = torch.randn(x0.shape, generator=generator, device="cpu").to(self.device)
        x_t = add_noise(x0, eps, self.alphas_cumprod[t.to(self.device)])
        errors = []
        with torch.no_grad(), (contextlib.nullcontext() if adapted else lora_lib.adapters_disabled(self.unet)):
            for i in range(0, len(x0), 64):
                errors.append((self._predict_for_label(x_t[i:i + 64], t[i:i + 64].to(self.device)) - eps[i:i + 64])
                              .square().mean(dim=(1, 2, 3)))
        return torch.cat(errors).mean()

    def sample(
        self,
        labels: list[int] | torch.Tensor,
        steps: int = 50,
        guidance_scale: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDIM samples (eta = 0) for class indices ``labels``; returns (B, 3, S, S) images in [0, 1].

        CFG in the same official form as SDS; guidance_scale defaults to the SDS setting.
        """
        s = self.sds.guidance_scale if guidance_scale is None else guidance_scale
        return ddim_sample(self.unet, self.config, labels, steps, s, generator)

    # -- instance adaptation (Sec. 3.2) -----------------------------------------------------------------
    def _predict_for_label(self, z_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        labels = torch.full((z_t.shape[0],), self._label, device=z_t.device, dtype=torch.long)
        return self._unet(z_t, t, labels)

    def finetune(
        self,
        images: torch.Tensor,
        masks: torch.Tensor,
        steps: int,
        generator: torch.Generator | None = None,
        progress: bool = True,
    ) -> list[float]:
        """LoRA on the attention projections, trained with the denoising loss on the source renders.

        images (N, 3, H, W) over black and masks (N, 1, H, W); each step composites random background
        colours (shared code with the SD prior, :func:`apap_mi.prior.lora.finetune_lora`). The class
        label is the current category, playing the part of SD's "a photo of sks {object}".
        Returns the loss per step.
        """
        self._check_weights_may_change("finetune")
        if not lora_lib.has_lora(self.unet):
            lora_lib.inject_lora(self.unet, rank=self.lora.rank, target_modules=self.lora.target_modules,
                                 alpha=self.lora.alpha, generator=generator)
        self.unet.train()
        try:
            losses = lora_lib.finetune_lora(
                self.unet, lambda x: to_model_space(x, self.image_size), self._predict_for_label,
                images.to(self.device, torch.float32), masks.to(self.device, torch.float32), self.alphas_cumprod,
                self.lora, steps, generator, progress,
            )
        finally:
            self.unet.eval()
        for p in self.unet.parameters():
            p.requires_grad_(False)  # SDS never needs gradients of the weights
        return losses

    def save_adapter(self, directory: str | Path) -> None:
        """The LoRA in the diffusers layout + metadata.json (object_name = the category it was trained for)."""
        if not lora_lib.has_lora(self.unet):
            raise ValueError("this TinyPrior has no LoRA adapter: call finetune() first")
        lora_lib.save_lora(self.unet, directory, LoRAMetadata(prompt=None, special_token=None, object_name=self.category))

    def load_adapter(self, directory: str | Path, object_name: str | None = None) -> None:
        """Load a LoRA saved by :meth:`save_adapter`; selects the category it was trained for (the one
        ``object_name`` names, when given)."""
        self._check_weights_may_change("load_adapter")
        meta = lora_lib.load_lora(self.unet, directory)
        for p in self.unet.parameters():
            p.requires_grad_(False)
        name = object_name if object_name is not None else (meta.object_name if meta is not None else None)
        if name is not None:
            self.set_category(match_category(name, self.config.categories))

    def save(self, directory: str | Path, extra: dict | None = None) -> None:
        """Write the base weights + config (the layout ``TinyPrior(directory)`` loads)."""
        if lora_lib.has_lora(self.unet):
            raise ValueError("this prior carries a LoRA adapter: save it with save_adapter(); save() writes base weights")
        save_tiny(directory, self.config, self.unet, extra)


@torch.no_grad()
def ddim_sample(
    unet: UNet2DModel,
    config: TinyPriorConfig,
    labels: list[int] | torch.Tensor,
    steps: int,
    guidance_scale: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Deterministic DDIM sampling with CFG eps_c + s (eps_c - eps_u); (B, 3, S, S) in [0, 1] on the CPU.

    Labels equal to the null class are sampled unconditionally.
    """
    device = next(unet.parameters()).device
    labels = torch.as_tensor(labels).long().to(device)
    B, S = labels.shape[0], config.image_size
    ddim = DDIMScheduler.from_config(build_scheduler(config).config)
    ddim.set_timesteps(steps)
    x = torch.randn((B, 3, S, S), generator=generator).to(device)
    null = torch.full_like(labels, config.null_class)
    uncond = (labels == config.null_class).view(-1, 1, 1, 1)
    was_training = unet.training
    unet.eval()
    for t in ddim.timesteps:
        tt = torch.full((2 * B,), int(t), device=device)
        eps = unet(torch.cat([x, x]), tt, class_labels=torch.cat([labels, null])).sample
        eps_c, eps_u = eps[:B], eps[B:]
        eps_hat = torch.where(uncond, eps_u, guided_noise(eps_c, eps_u, guidance_scale))
        x = ddim.step(eps_hat, t, x).prev_sample
    unet.train(was_training)
    return ((x.clamp(-1, 1) + 1) / 2).cpu()


def match_category(object_name: str | None, categories: tuple[str, ...]) -> str | None:
    """The category an object name refers to, or None.

    Case-insensitive, with any run of non-letters read as a space; matches the whole name or a run of
    its words, singular or plural ("Floor lamp" and "floor_lamp_03" -> floor_lamp, "dining tables" ->
    table), so APAP-Synth object names and everyday names map to their class.
    """
    if not object_name:
        return None

    def words(text: str) -> str:
        return " " + " ".join(w for w in re.split(r"[^a-z]+", text.lower()) if w) + " "

    name = words(object_name)
    for c in categories:
        key = words(c).strip()
        if f" {key} " in name or f" {key}s " in name:
            return c
    return None


def save_tiny(directory: str | Path, config: TinyPriorConfig, unet: UNet2DModel, extra: dict | None = None) -> None:
    """``directory/unet.safetensors`` + ``directory/config.json`` ({format, model: config, training: extra})."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in unet.state_dict().items()}
    save_file(state, str(directory / WEIGHTS_FILE))
    meta = {"format": FORMAT_VERSION, "model": config.to_dict(), "training": extra or {}}
    (directory / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")


def categories_of(model: str | Path | None = None) -> tuple[str, ...]:
    """The categories of the weights in ``model`` (None: the shipped ones), read from their config alone
    (no network is built): what :attr:`TinyPrior.knows_object` will match an object name against."""
    return tuple(read_config(Path(model) if model is not None else default_weights_dir()).categories)


def read_config(directory: Path) -> TinyPriorConfig:
    """The model config in ``directory``'s config.json (written by :func:`save_tiny`), its format checked."""
    cfg_path = directory / CONFIG_FILE
    meta = json.loads(cfg_path.read_text())
    if meta.get("format") != FORMAT_VERSION:
        raise ValueError(f"{cfg_path}: format {meta.get('format')!r}, this version reads format {FORMAT_VERSION}")
    return TinyPriorConfig.from_dict(meta["model"])


def load_tiny(directory: str | Path) -> tuple[TinyPriorConfig, UNet2DModel]:
    """Read a directory written by :func:`save_tiny`; clear errors when files are missing or mismatched."""
    directory = Path(directory)
    cfg_path, w_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    missing = [p.name for p in (cfg_path, w_path) if not p.is_file()]
    if missing:
        raise FileNotFoundError(
            f"no embedded-prior weights in {directory} (missing {', '.join(missing)}). The package ships them in "
            f"apap_mi/data/tiny_prior/; reinstall the package, or train new ones with "
            f"`apap-mi train-prior --out DIR` and pass that DIR's `final/` folder"
        )
    config = read_config(directory)
    unet = build_unet(config)
    state = load_file(str(w_path))
    try:
        unet.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{w_path} does not match the architecture in {cfg_path}: {exc}") from None
    return config, unet
