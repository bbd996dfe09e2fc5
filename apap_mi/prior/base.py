"""The interface every image prior of Alg. 1 implements, and the SDS arithmetic they share.

Images cross this interface as torch tensors of shape (B, 3, H, W), values in [0, 1], on the
prior's device. A prior resizes them to the resolution it works at.
"""

from __future__ import annotations

import abc
import contextlib
from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass
class SDSConfig:
    """Score distillation settings (DreamFusion / official APAP defaults)."""

    t_min: float = 0.02
    """Lower end of t ~ U[t_min, t_max], as a fraction of the training timesteps."""
    t_max: float = 0.98
    """Upper end of the timestep range."""
    guidance_scale: float = 100.0
    """s in the official CFG form eps_text + s (eps_text - eps_uncond)."""
    grad_clip: float = 2.0
    """|w(t)(eps_hat - eps)| is clamped to this value; NaNs are zeroed, +-inf become +-grad_clip."""
    draws: int = 1
    """(t, eps) draws averaged per SDS gradient (1: the paper's single draw). The average of K draws has
    1/K of the variance of one, at the cost of K denoiser evaluations (one batched call where the prior
    can batch them: ``Prior.batched_draws``)."""
    t_max_end: float | None = None
    """Upper end of the timestep range at the end of the SecondStage: t_max falls linearly from ``t_max``
    to it over the stage (a decreasing schedule, as in DreamTime, Huang et al. 2023: coarse structure
    first, detail last); None -> ``t_max`` throughout (the paper's uniform sampling)."""
    denoise_steps: int = 1
    """k: deterministic DDIM steps (eta 0) from x_t down to x_0 whose result replaces the one-step
    prediction in the gradient (:func:`implied_noise`). 1 is the paper's SDS exactly: the implied noise of one
    step is eps_hat itself. k > 1 scores the render against the prior's k-step denoising of it, a cleaner
    estimate of the image the prior would make of it, at k denoiser calls per gradient (as the multi-step
    targets of SDEdit, Meng et al. 2022, and DreamGaussian's refinement stage, Tang et al. 2024)."""


def timestep_range(cfg: SDSConfig, progress: float = 0.0) -> tuple[float, float]:
    """(t_min, t_max) at ``progress`` in [0, 1] of the SecondStage, as fractions of the training steps."""
    if cfg.t_max_end is None:
        return cfg.t_min, cfg.t_max
    p = min(max(float(progress), 0.0), 1.0)
    return cfg.t_min, cfg.t_max + p * (cfg.t_max_end - cfg.t_max)


def sample_timestep(num_train_timesteps: int, cfg: SDSConfig, generator: torch.Generator | None,
                    progress: float = 0.0) -> int:
    """t ~ U[t_min, t_max] of the training timesteps, as an integer index (the range at ``progress``:
    :func:`timestep_range`)."""
    t_min, t_max = timestep_range(cfg, progress)
    lo = int(round(t_min * num_train_timesteps))
    hi = int(round(t_max * num_train_timesteps))
    return int(torch.randint(lo, hi + 1, (1,), generator=generator).item())


def guided_noise(eps_cond: torch.Tensor, eps_uncond: torch.Tensor, scale: float) -> torch.Tensor:
    """Official APAP form of classifier-free guidance: eps_c + s (eps_c - eps_u)."""
    return eps_cond + scale * (eps_cond - eps_uncond)


def ddim_timesteps(t: torch.Tensor, steps: int) -> list[torch.Tensor]:
    """The timesteps of a k-step DDIM descent from t to 0: t (k - j) // k for j = 0 .. k-1, per entry of
    the (B,) integer tensor ``t`` (the last step goes from t // k to x_0)."""
    return [(t * (steps - j)) // steps for j in range(steps)]


def implied_noise(x_t: torch.Tensor, x0_hat: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """The noise that takes x0_hat to x_t at alpha_bar: (x_t - sqrt(alpha_bar) x0_hat) / sqrt(1 - alpha_bar).

    Put in the place of eps_hat in :func:`sds_gradient`, w(t) (implied - eps) = w(t) sqrt(alpha_bar / (1 - alpha_bar))
    (x_0 - x0_hat): the pull of the render x_0 towards x0_hat. For the one-step prediction x0_hat =
    (x_t - sqrt(1 - alpha_bar) eps_hat) / sqrt(alpha_bar) it is eps_hat itself, so SDS and DDS are the case k = 1
    of a k-step denoising x0_hat (``SDSConfig.denoise_steps``)."""
    a = alpha_bar.view(-1, 1, 1, 1)
    return (x_t - a.sqrt() * x0_hat) / (1.0 - a).sqrt()


def sds_gradient(eps_hat: torch.Tensor, eps: torch.Tensor, alpha_bar_t: torch.Tensor, clip: float) -> torch.Tensor:
    """w(t) (eps_hat - eps) of Eqn. 6 with w(t) = 1 - alpha_bar_t, clamped to +-clip.

    As the official code (``torch.nan_to_num(grad)`` then ``torch.clamp``): NaNs become 0, +-inf the
    largest finite values and so, clamped, +-clip: an overflowing entry pushes as hard as allowed, in its
    own direction, rather than not at all.
    """
    g = (1.0 - alpha_bar_t) * (eps_hat - eps)
    g = torch.nan_to_num(g, nan=0.0)
    return g.clamp(-clip, clip)


def dds_gradient(eps_hat: torch.Tensor, eps_hat_ref: torch.Tensor, alpha_bar_t: torch.Tensor,
                 clip: float) -> torch.Tensor:
    """w(t) (eps_hat(x_t) - eps_hat(x_t^ref)), clamped as :func:`sds_gradient`: the delta denoising score
    (DDS; Hertz, Aberman and Cohen-Or, ICCV 2023).

    x_t and x_t^ref are the image and a reference noised with the same t and eps. The SDS gradient of the
    reference is subtracted from the image's: in expectation SDS(x) - SDS(x_ref), so the reference is a
    fixed point and whatever pull the prior exerts on it (towards its family's mean, where it draws the
    family coarsely) cancels; and eps itself cancels, so what is left of the noise is the difference of
    two strongly correlated predictions. Near the reference, for a locally Gaussian prior with covariance
    S, the gradient is about S^-1 (x - x_ref): a change along the family's own variation (a taller table)
    costs little, one across it (a tilted top, a foot off the floor) costs much.
    """
    return sds_gradient(eps_hat, eps_hat_ref, alpha_bar_t, clip)


def sds_surrogate(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Loss whose gradient w.r.t. ``x`` is ``grad / x.numel()``.

    0.5 * mean((x - (x - grad).detach())^2), as the official code. The mean reduction divides the SDS
    gradient by the number of elements of x (e.g. 4*64*64 latents for SD at 512^2), which is part of
    what sets its balance against L_h at w_sds = 1.
    """
    target = (x - grad).detach()
    return 0.5 * torch.nn.functional.mse_loss(x, target, reduction="mean")


class Prior(abc.ABC):
    """An image prior that scores renders of the deforming mesh (Alg. 1, L_SDS)."""

    name: str = "prior"
    batched_draws: bool = False
    """Whether :meth:`sds_loss` honours ``sds.draws`` > 1 (the embedded prior does, in one batched call)."""
    supports_reference: bool = False
    """Whether :meth:`sds_loss` takes a ``reference`` (the delta denoising score, :func:`dds_gradient`)."""
    supports_denoise_steps: bool = False
    """Whether :meth:`sds_loss` honours ``sds.denoise_steps`` > 1 (the k-step denoising, :func:`implied_noise`)."""

    @property
    def knows_object(self) -> bool:
        """Whether the prior has a model of the object it is asked about. A text-to-image prior (SD) does;
        the embedded prior only when the object's name matched one of its categories. Where it does not,
        the SecondStage's trust region holds its change back (``DeformConfig.trust_iou``)."""
        return True
    image_size: int = 64
    """Resolution (square) the prior works at; renders are resized to it."""
    sds: SDSConfig
    """The score distillation settings :meth:`sds_loss` uses (timestep range, guidance scale, clamp).
    Every subclass sets it in ``__init__``; a caller may replace it for a run, e.g. with
    ``dataclasses.replace(prior.sds, t_max=0.5)``."""

    @abc.abstractmethod
    def sds_loss(self, images: torch.Tensor, generator: torch.Generator | None = None,
                 progress: float = 0.0, reference: torch.Tensor | None = None) -> torch.Tensor:
        """Scalar SDS loss for (B, 3, H, W) images in [0, 1]; its gradient is the SDS gradient of Eqn. 6.

        ``progress`` in [0, 1] is how far the SecondStage has come; it matters only with a timestep
        schedule (``sds.t_max_end``). ``reference`` (images of the same shape, e.g. the source's renders
        from the same views over the same backgrounds) turns it into the delta denoising score
        (:func:`dds_gradient`): the same (t, eps) noises the reference too, and the gradient is the difference
        of the two noise predictions. ``deform`` refuses 'dds' for a prior whose ``supports_reference`` is False."""

    def fixed_weights(self) -> contextlib.AbstractContextManager:
        """A block within which the prior's weights and adapters stay as they are (the SecondStage, which
        calls :meth:`sds_loss` hundreds of times with the same network). A prior may then prepare a faster
        form of its network that computes the same numbers; the base class does nothing. Training or
        loading an adapter inside the block is refused by the priors that prepare one."""
        return contextlib.nullcontext()

    def denoising_error(self, images: torch.Tensor, timesteps: int = 24,
                        generator: torch.Generator | None = None, adapted: bool = False) -> torch.Tensor:
        """Scalar: how unlikely the prior finds (B, 3, H, W) images in [0, 1] (lower: more plausible), for
        the SecondStage's gate (``DeformConfig.min_prior_gap``), without any instance adapter (with it:
        ``adapted``); the embedded prior implements it."""
        raise NotImplementedError(f"prior '{self.name}' has no denoising error; use --min-prior-gap 0")

    def finetune(
        self,
        images: torch.Tensor,
        masks: torch.Tensor,
        steps: int,
        generator: torch.Generator | None = None,
        progress: bool = True,
    ) -> list[float]:
        """Instance adaptation (LoRA) on renders of the source mesh; returns the loss per step.

        ``images`` (N, 3, H, W) are renders over black and ``masks`` (N, 1, H, W) their coverage, so
        a random background colour can be composited at each step.
        """
        raise NotImplementedError(f"{type(self).__name__} has no instance adaptation")

    def save_adapter(self, directory: str | Path) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no adapter to save")

    def load_adapter(self, directory: str | Path, object_name: str | None = None) -> None:
        """Load an adapter folder (:mod:`apap_mi.prior.adapters`); its metadata.json names the instance
        unless ``object_name`` (a name the user gave) does."""
        raise NotImplementedError(f"{type(self).__name__} has no adapter to load")

    def for_rig(self, rig: str) -> "Prior":
        """The prior for renders from camera rig ``rig`` (``apap_mi.presets.RIGS``), which ``deform`` asks for before
        the SecondStage. A prior that models every view (SD, the embedded DDPM) is itself; the exemplar prior keeps
        only its exemplars of that rig."""
        return self

    @property
    def has_denoising_error(self) -> bool:
        return type(self).denoising_error is not Prior.denoising_error

    @property
    def supports_finetune(self) -> bool:
        return type(self).finetune is not Prior.finetune


class NoPrior(Prior):
    """The "none" prior: L_SDS = 0 (Alg. 1 reduces to the L_h optimisation)."""

    name = "none"

    def __init__(self) -> None:
        self.sds = SDSConfig()  # the interface's; L_SDS = 0 whatever it says

    supports_reference = True

    def sds_loss(self, images: torch.Tensor, generator: torch.Generator | None = None,
                 progress: float = 0.0, reference: torch.Tensor | None = None) -> torch.Tensor:
        return images.sum() * 0.0


def composite(images: torch.Tensor, masks: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """images + (1 - mask) * background, for (B,3,H,W) renders over black and (B,1,H,W) masks."""
    return images + (1.0 - masks) * background.view(-1, 3, 1, 1)
