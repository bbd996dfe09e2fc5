"""The exemplar prior: the exact denoiser of a set of training renders, as an SDS prior.

A diffusion model's network approximates the posterior mean E[x_0 | x_t] of its training distribution.
For a finite set of renders that mean has a closed form (the "optimal denoiser" of the empirical
distribution; Karras et al. 2022, Sec. 2; Scarvelis, Borde and Solomon, "Closed-form diffusion models",
2023), so no network need be trained: this prior computes it from the renders themselves. With
y = x_t / sqrt(alpha_bar) and sigma^2 = (1 - alpha_bar) / alpha_bar, each exemplar i is weighted by its
Gaussian likelihood exp(-||y - x_i||^2 / (2 (sigma^2 + h^2))) and x0_hat is the weighted mean of the
exemplars, each moved towards y by h^2 / (sigma^2 + h^2): the exemplars smoothed by a Gaussian kernel of
width h (``bandwidth``; h = 0 is the bare empirical distribution).

What the embedded DDPM learns, this prior has exactly, and only that: images of the families' samples.
It is conditioned on the category by using only that category's exemplars (the null class uses all).

The renders are over black with coverage masks, as the DDPM's training data (:class:`RenderSet`); a
uniform background colour b is composited as SDS's renders have. b is not known to the prior, so it is
integrated out per exemplar in closed form (a flat prior on b: the likelihood is Gaussian in b), which
also gives the posterior mean of b that composites the exemplar's x0. Mirror images count as exemplars,
as the DDPM's flip augmentation.

It implements :class:`apap_mi.prior.tiny.TinyPrior`'s noise prediction (``_unet``), so SDS, DDS, the
k-step denoising, the gate's denoising error and the category matching are the embedded prior's own code.
It has no instance adaptation (``supports_finetune`` is False): the SecondStage's delta denoising score already
makes the source a fixed point.
"""

from __future__ import annotations

import contextlib
import copy
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F_nn

from apap_mi.errors import InputFileError
from apap_mi.prior.base import SDSConfig
from apap_mi.prior.tiny import TinyPrior, TinySDSConfig, build_scheduler, match_category
from apap_mi.prior.tiny_config import TinyPriorConfig

EXEMPLARS_FILE = "exemplars.npz"
KINDS = ("2d", "3d")
"""The rigs an exemplar can be rendered from (the RenderSet's kinds)."""
CONFIG_FILE = "exemplar_config.json"


@dataclass
class ExemplarConfig:
    """Settings of the exemplar prior (saved beside its renders as ``exemplar_config.json``)."""

    image_size: int = 32
    """Square resolution the denoiser works at; exemplars and renders are resized to it (antialiased)."""
    bandwidth: float = 0.0
    """h: width of the Gaussian kernel that smooths the exemplars, in model-space units ([-1, 1] pixels)."""
    neighbours: int = 0
    """k: 0 -> the posterior mean of the exemplars themselves (the module docstring), which at low noise is the
    nearest exemplar; k >= 2 -> that of a Gaussian fitted to the k exemplars nearest to the image (each over its
    best background), a local linear model of the family around it (manifold Parzen windows, Vincent and
    Bengio 2003): a shape between exemplars, along the family's own variation, is then a likely one."""
    num_train_timesteps: int = 1000
    """T of the noise schedule (the embedded DDPM's, so SDS's timestep settings mean the same)."""
    beta_schedule: str = "squaredcos_cap_v2"
    """Noise schedule (the embedded DDPM's)."""


@dataclass
class ExemplarSDSConfig(TinySDSConfig):
    """SDS settings of the exemplar prior: the embedded prior's, without classifier-free guidance (the
    category's posterior is exact, so nothing is to be made up for)."""

    guidance_scale: float = 0.0
    """s of eps_c + s (eps_c - eps_u); 0: the category's exact posterior alone."""


class ExemplarPrior(TinyPrior):
    """The closed-form denoiser of a set of renders (module docstring) as an SDS prior.

    ``images`` (N, S, S, 3) uint8 renders over black, ``masks`` (N, S, S) uint8 coverage, ``labels`` (N,)
    category indices into ``categories``, ``kinds`` (N,) the camera rig each was rendered from: '2d' (the planar
    mesh's front view) or '3d' (one of the 3D rig's four views; None: all '2d'). The prior scores a render against
    the exemplars of one kind, ``kind`` (the first of '2d', '3d' the set has; :meth:`for_rig` picks another for a run).
    :meth:`load` reads a folder written by :func:`save_exemplars`.
    """

    name = "exemplar"

    def __init__(self, images: np.ndarray, masks: np.ndarray, labels: np.ndarray, categories: tuple[str, ...],
                 config: ExemplarConfig | None = None, category: str | None = None, sds: SDSConfig | None = None,
                 device: str | torch.device = "cpu", object_name: str | None = None,
                 kinds: np.ndarray | None = None) -> None:
        config = config if config is not None else ExemplarConfig()
        if config.bandwidth < 0:
            raise ValueError(f"bandwidth must be >= 0, got {config.bandwidth}")
        if len(images) == 0 or len(images) != len(masks) or len(images) != len(labels):
            raise ValueError(f"need as many images, masks and labels (at least one), got {len(images)}, "
                             f"{len(masks)}, {len(labels)}")
        self.exemplar = config
        self.config = TinyPriorConfig(categories=tuple(categories), image_size=config.image_size,
                                      num_train_timesteps=config.num_train_timesteps,
                                      beta_schedule=config.beta_schedule)
        self.device = torch.device(device)
        self.scheduler = build_scheduler(self.config)
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.sds = sds if sds is not None else ExemplarSDSConfig()
        self.lora = None
        self.image_size = config.image_size
        self.unet = torch.nn.Module()  # no network: the base class's adapter switches find nothing to switch
        self._traces = self._merged = None
        self.category = None
        self._images, self._masks = np.asarray(images), np.asarray(masks)  # uint8, converted per class on first use
        self._labels = np.asarray(labels, dtype=np.int64)
        self._kinds = np.full(len(images), "2d") if kinds is None else np.asarray(kinds).astype(str)
        if len(self._kinds) != len(images) or not set(self._kinds) <= set(KINDS):
            raise ValueError(f"kinds must give one of {KINDS} per exemplar, got {sorted(set(self._kinds))} for "
                             f"{len(self._kinds)} of {len(images)}")
        self.kind = self.kinds_present[0]
        self._cache: dict[tuple[str, int], tuple[torch.Tensor, ...]] = {}  # shared by for_rig's copies
        if category is None and object_name is not None:
            category = match_category(object_name, self.config.categories)
        self.set_category(category)

    # -- loading -------------------------------------------------------------------------------------
    @classmethod
    def load(cls, directory: str | Path, config: ExemplarConfig | None = None, **options) -> "ExemplarPrior":
        """The exemplar prior of a folder written by :func:`save_exemplars`, with its own settings unless
        ``config`` is given; ``options`` as the constructor's (category, sds, device, object_name)."""
        directory = Path(directory)
        if not (directory / EXEMPLARS_FILE).is_file():
            raise InputFileError(f"--model {directory} holds no {EXEMPLARS_FILE} (an exemplar set): give a folder "
                                 "written by experiments/exemplar_prior.py build, or leave --model out for the shipped set")
        config = read_exemplar_config(directory) if config is None else config
        with np.load(directory / EXEMPLARS_FILE) as z:
            kinds = z["kinds"] if "kinds" in z.files else None  # sets written before the 3D views: all 2D
            return cls(z["images"], z["masks"], z["labels"], tuple(str(c) for c in z["categories"]), config,
                       kinds=kinds, **options)

    def save(self, directory: str | Path, extra: dict | None = None) -> None:
        raise NotImplementedError("write the exemplar set with save_exemplars()")

    # -- which renders -------------------------------------------------------------------------------
    @property
    def kinds_present(self) -> tuple[str, ...]:
        """The rigs the set has exemplars of ('2d', '3d')."""
        return tuple(k for k in KINDS if k in self._kinds)

    def _missing_kind(self, kind: str) -> str:
        return (f"this exemplar set has no renders of the {kind!r} rig (it has {', '.join(self.kinds_present)}); "
                f"render them with experiments/exemplar_prior.py render --kind {kind} and build the set with "
                f"--kinds {' '.join(sorted(set(self.kinds_present) | {kind}))}")

    def for_rig(self, rig: str) -> "ExemplarPrior":
        """This prior scoring renders of camera rig ``rig`` against the exemplars rendered from it: the 3D rig's
        four views ('3d') or the planar mesh's front view ('2d', '2d_far'). A shallow copy (it shares the
        exemplars) unless the kind is already this one; ValueError if the set has none of that rig."""
        kind = "3d" if rig == "3d" else "2d"
        if kind == self.kind:
            return self
        if kind not in self.kinds_present:
            raise ValueError(self._missing_kind(kind))
        other = copy.copy(self)
        other.kind = kind
        return other

    # -- the denoiser --------------------------------------------------------------------------------
    def _unet(self, x_t: torch.Tensor, t: torch.Tensor, labels: torch.Tensor, traced: bool = False) -> torch.Tensor:
        """eps_hat of x_t at timesteps t (B,) for class ``labels`` (B,): the noise implied by the posterior
        mean :meth:`posterior_mean` (the exact prediction of a network trained to convergence on the exemplars)."""
        a = self.alphas_cumprod[t.to(self.device)].view(-1, 1, 1, 1)
        x0_hat = self.posterior_mean(x_t, a, labels)
        return (x_t - a.sqrt() * x0_hat) / (1.0 - a).sqrt()

    @torch.no_grad()
    def posterior_mean(self, x_t: torch.Tensor, alpha_bar: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """E[x_0 | x_t] (B, 3, S, S) under the exemplars of each image's class (all of them for the null class),
        each composited over the posterior mean of its background colour, smoothed by ``bandwidth``."""
        a = alpha_bar.reshape(-1)
        y = x_t / a.sqrt().view(-1, 1, 1, 1)
        var = (1.0 - a) / a + self.exemplar.bandwidth ** 2  # (B,) sigma^2 + h^2
        out = torch.empty_like(x_t)
        for label in labels.unique().tolist():
            rows = (labels == label).nonzero().view(-1)
            out[rows] = self._mean_of(y[rows], var[rows], int(label))
        return out

    def _stats(self, label: int) -> tuple[torch.Tensor, ...]:
        """The exemplars of class ``label`` (all for the null class) of the prior's ``kind``, and their mirror images, at
        the working size, as (U (K, 3, P): 2 rgb - 1 over black, N (K, P): 1 - coverage, ||n||^2 (K,), ||u_c||^2 (K, 3),
        <u_c, n> (K, 3)), made at the (kind, class)'s first use."""
        key = (self.kind, label)
        if key not in self._cache:
            ours = self._kinds == self.kind
            pick = np.flatnonzero(ours if label == self.config.null_class else ours & (self._labels == label))
            if len(pick) == 0:
                raise ValueError(f"this exemplar set has no {self.kind!r} renders of {self.config.categories[label]!r}")
            u, n = _model_space(self._images[pick], self._masks[pick], self.image_size)
            U = torch.cat([u, u.flip(-1)]).flatten(2).to(self.device)  # mirror images count (the DDPM's flips)
            Nn = torch.cat([n, n.flip(-1)]).flatten(1).to(self.device)
            self._cache[key] = (U, Nn, (Nn * Nn).sum(-1).clamp_min(1e-6), (U * U).sum(-1),
                                torch.einsum("kcp,kp->kc", U, Nn))
        return self._cache[key]

    def _mean_of(self, y: torch.Tensor, var: torch.Tensor, label: int) -> torch.Tensor:
        """Posterior mean for model-space images y (B, 3, S, S) at variances var (B,) over the exemplars of ``label``."""
        U, Nn, nn_, uu, un = self._stats(label)
        Y = y.flatten(2)  # (B, 3, P)
        # per channel c: r = y_c - u_ic; residual after the best background b: ||r||^2 - <r, n_i>^2 / ||n_i||^2
        yu = torch.bmm(Y.transpose(0, 1), U.permute(1, 2, 0)).permute(1, 2, 0)  # (B, K, 3)
        yn = (Y @ Nn.T).transpose(1, 2)  # (B, K, 3)
        rr = (Y * Y).sum(-1)[:, None, :] - 2 * yu + uu[None]
        rn = yn - un[None]
        resid = (rr - rn * rn / nn_[None, :, None]).sum(-1)  # (B, K)
        # the flat prior on b integrates to (2 pi var / (4 ||n||^2))^(3/2): a larger background is less certain
        logw = -resid / (2 * var[:, None]) - 1.5 * torch.log(nn_)[None]
        b = (rn / (2 * nn_[None, :, None])).clamp(0.0, 1.0)  # (B, K, 3) mean background per exemplar, in [0, 1]
        if self.exemplar.neighbours >= 2:
            return self._local_gaussian_mean(Y, var, logw, b, U, Nn).view_as(y)
        w = torch.softmax(logw, dim=1)  # (B, K)
        x0 = (w @ U.flatten(1)).view_as(Y) + 2 * torch.bmm((w[..., None] * b).transpose(1, 2), Nn[None].expand(len(Y), -1, -1))
        h2 = self.exemplar.bandwidth ** 2
        if h2 > 0:  # each smoothed exemplar's posterior mean moves towards y by h^2 / (sigma^2 + h^2)
            s = (h2 / var).view(-1, 1, 1)
            x0 = (1 - s) * x0 + s * Y
        return x0.view_as(y)

    def _local_gaussian_mean(self, Y, var, logw, b, U, Nn) -> torch.Tensor:
        """E[x_0 | y] (B, 3, P) under N(mu, C), mu and C the mean and covariance of the k exemplars of largest
        posterior weight ``logw`` (B, K), each over its background ``b`` (B, K, 3): mu + C (C + var I)^-1 (y - mu),
        through the SVD of the k centred exemplars (C has rank k - 1)."""
        k = min(self.exemplar.neighbours, U.shape[0])
        idx = logw.topk(k, dim=1).indices  # (B, k)
        out = []
        for i in range(len(Y)):
            X = U[idx[i]] + 2 * b[i, idx[i]][:, :, None] * Nn[idx[i]][:, None, :]  # (k, 3, P)
            X = X.flatten(1)
            mu = X.mean(0)
            _, S, Vh = torch.linalg.svd(X - mu, full_matrices=False)
            lam = S * S / k  # eigenvalues of C
            r = Y[i].flatten() - mu
            out.append(mu + Vh.T @ (lam / (lam + var[i]) * (Vh @ r)))
        return torch.stack(out).view_as(Y)

    def _guided(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The SDS noise prediction: the category's exact posterior (no unconditional term) unless
        ``sds.guidance_scale`` asks for classifier-free guidance against all exemplars."""
        if self.sds.guidance_scale == 0 or self._label == self.config.null_class:
            labels = torch.full((len(x_t),), self._label, device=self.device, dtype=torch.long)
            return self._unet(x_t, t, labels)
        return super()._guided(x_t, t)

    def fixed_weights(self):
        return contextlib.nullcontext(self)

    @property
    def supports_finetune(self) -> bool:
        return False

    def finetune(self, images, masks, steps, generator=None, progress=True):
        raise NotImplementedError("the exemplar prior has no instance adaptation")


def _model_space(images: np.ndarray, masks: np.ndarray, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 (N, S, S, 3) renders over black and (N, S, S) masks -> 2 rgb - 1 (N, 3, size, size) and
    1 - coverage (N, 1, size, size), resized with the prior's antialiased bilinear filter."""
    rgb = torch.as_tensor(np.asarray(images)).permute(0, 3, 1, 2).float() / 255.0
    m = torch.as_tensor(np.asarray(masks))[:, None].float() / 255.0
    if rgb.shape[-1] != size:
        rgb = F_nn.interpolate(rgb, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        m = F_nn.interpolate(m, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return rgb * 2.0 - 1.0, 1.0 - m


def default_exemplar_dir() -> Path:
    """The exemplar set shipped inside the package."""
    from importlib import resources

    return Path(str(resources.files("apap_mi") / "data" / "exemplar_prior"))


def exemplar_categories(directory: str | Path | None = None) -> tuple[str, ...]:
    """The category names of an exemplar set (the shipped one by default), without loading its renders."""
    directory = Path(directory) if directory is not None else default_exemplar_dir()
    with np.load(directory / EXEMPLARS_FILE) as z:
        return tuple(str(c) for c in z["categories"])


def read_exemplar_config(directory: str | Path) -> ExemplarConfig:
    """The settings saved beside an exemplar set (the defaults where there are none)."""
    path = Path(directory) / CONFIG_FILE
    return ExemplarConfig(**json.loads(path.read_text())) if path.is_file() else ExemplarConfig()


def save_exemplars(directory: str | Path, images: np.ndarray, masks: np.ndarray, labels: np.ndarray,
                   categories: tuple[str, ...], config: ExemplarConfig, kinds: np.ndarray | None = None) -> Path:
    """Write an exemplar set (the layout :meth:`ExemplarPrior.load` reads); ``kinds`` None: all '2d' (and no
    ``kinds`` array is written, so a 2D set's file is as before)."""
    from dataclasses import asdict

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = dict(images=images, masks=masks, labels=labels, categories=np.array(categories))
    if kinds is not None and set(np.asarray(kinds).astype(str)) != {"2d"}:
        arrays["kinds"] = np.asarray(kinds).astype("U2")
    np.savez_compressed(directory / EXEMPLARS_FILE, **arrays)
    (directory / CONFIG_FILE).write_text(json.dumps(asdict(config), indent=2) + "\n")
    return directory
