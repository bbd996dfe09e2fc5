"""The typed configuration of Alg. 1 (:class:`DeformConfig`); imports no torch, so the command line can
check every setting before it loads anything heavy."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from apap_mi.edit import Edit
from apap_mi.errors import ConfigError
from apap_mi.geometry.mesh import Mesh
from apap_mi.options import INITS, LOOKS, PRIORS, STAGES


def _flag(name: str) -> str:
    """A config field as its command-line flag (``iters_first`` -> ``--iters-first``)."""
    return "--" + name.replace("_", "-")


@dataclass
class DeformConfig:
    """Settings of Alg. 1. Defaults are the paper's (supplementary Sec. B) unless stated."""

    prior: str = "tiny"
    """Image prior for L_SDS: 'tiny' (embedded DDPM shipped with the package), 'sd' (Stable Diffusion
    2.1-base + LoRA, the paper's) or 'none' (L_h only: the SecondStage is skipped)."""
    dim: str = "auto"
    """'2d' (one front view), '3d' (four canonical views) or 'auto' (planar mesh -> 2d)."""
    iters_first: int = 300
    """M: FirstStage iterations of L_h."""
    iters_second: int | None = None
    """N: SecondStage iterations of L_h + L_SDS; None -> 700 for 2D, 1000 for 3D."""
    lr: float = 1e-3
    """Adam learning rate on J in both stages (the paper's), unless ``lr_second`` is set."""
    lr_second: float | None = None
    """Adam learning rate of the SecondStage; None -> ``lr``. Adam normalises each entry's step (at
    most about lr per iteration), so where L_h is flat the SDS gradient moves J by up to this much
    per iteration whatever w_sds is; w_sds only reweighs L_SDS where L_h also pulls. This, more
    than w_sds, bounds how far a noisy prior can push the shape (experiments/results/sds_strength.md)."""
    look: str = "unlit"
    """Look of the renders the prior sees: 'unlit' (the paper's: the texture or vertex colours, no
    shading) or 'shaded' (diffuse, a key light and a dim environment). Unlit, a 3D mesh with neither
    texture nor vertex colours is a flat grey silhouette, so the prior sees nothing of its shape
    inside the outline; 'shaded' shows it. The pictures (summary.png, optim.gif) use this look too,
    except for such plain 3D meshes, which they always show shaded (``outputs.picture_look``)."""
    sds_t_max: float | None = None
    """Upper end of the SDS timestep range t ~ U[t_min, t_max] (fractions of the training steps);
    None -> the prior's own (0.98, the paper's, for both shipped priors). Lower values keep the
    prior on fine detail: at high t it only sees a blurred silhouette of the render."""
    w_h: float = 1.0
    """Weight of the handle loss L_h."""
    w_sds: float = 1.0
    """Weight of L_SDS."""
    anchor_weight: float = 1.0
    """lambda of Eqn. 3 (the official code's constraint weight)."""
    region_radius: float | None = None
    """r of region handles/anchors in normalised units; None -> the edit's (0.01 by default)."""
    region_handles: bool | None = None
    """Grow handles into regions of radius r; None -> True for 2D, False for 3D (as the paper)."""
    region_anchors: bool = True
    """Grow anchors into regions of radius r (the paper does, in 2D and 3D)."""
    init: str = "lh"
    """FirstStage variant (Table 1): 'lh' (optimise L_h), 'arap' (ARAP result) or 'poisson'
    (Poisson solve with the handles as hard constraints)."""
    stages: str = "both"
    """'both' (Alg. 1), 'first' (L_h only) or 'second' (SecondStage from J_0)."""
    lora: bool = True
    """Instance adaptation of the prior with LoRA on renders of the source (Sec. 3.2)."""
    lora_steps: int | None = None
    """LoRA steps; None -> 60 for 2D, 200 for 3D (the paper's)."""
    resolution: int | None = None
    """Render resolution; None -> the prior's preset: 512 for 'sd' (the paper's), twice the embedded
    prior's working size for 'tiny' (a 48 px model gets 96 px renders, resized down with
    antialiasing: a CPU preset, as the model works at low resolution), 256 for 'none' (pictures only)."""
    spp: int = 4
    """Samples per pixel of the differentiable renders (anti-aliasing)."""
    seed: int = 0
    """Seed of every random choice (views, backgrounds, timesteps, noise, render samples)."""
    model: str | None = None
    """Stable Diffusion model id or local diffusers directory (prior 'sd')."""
    object_name: str | None = None
    """Object name for the prompt / class of the prior; None -> the mesh's metadata."""
    device: str = "cpu"
    """Torch device of J, the solve's outputs and the prior; 'cuda' also selects cuda_ad_rgb."""
    variant: str | None = None
    """Mitsuba variant; None -> llvm_ad_rgb on CPU, cuda_ad_rgb on CUDA."""
    checkpoint_every: int = 50
    """Write state.pt every this many iterations (and at the end of each stage)."""
    frame_every: int = 10
    """Keep a frame for optim.gif every this many iterations (0: no animation)."""
    picture_resolution: int = 256
    """Resolution of summary.png and optim.gif frames (at least the optimiser's own)."""
    drop_floating: bool = False
    """Drop connected components that hold no anchor instead of stopping with an error."""
    torch_threads: int | None = None
    """Torch intra-op threads during the run; None -> 1 with the embedded prior (its small kernels gain
    nothing from more threads, and under load two threads made each SDS step 10-30x slower),
    torch's own setting otherwise."""
    deterministic: bool = False
    """Run Dr.Jit on one thread so the render gradients (float atomics) always sum in the same order:
    runs are then bitwise reproducible and --resume continues to exactly the uninterrupted result.
    Off by default: with several threads results agree only to ~1e-7 per gradient, which Adam can
    amplify on near-zero components, and one thread renders about half as fast on two cores."""

    def validate(self) -> "DeformConfig":
        """Raise :class:`ConfigError` naming the first setting outside its range; returns ``self``."""
        for name, choices in (("prior", PRIORS), ("init", INITS), ("stages", STAGES), ("look", LOOKS),
                              ("dim", ("auto", "2d", "3d"))):
            if getattr(self, name) not in choices:
                raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {getattr(self, name)!r}")
        for name in ("iters_first", "iters_second", "lora_steps", "checkpoint_every", "frame_every", "seed"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ConfigError(f"{_flag(name)} must be 0 or more, got {value}")
        for name in ("resolution", "picture_resolution", "spp", "torch_threads"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"{_flag(name)} must be at least 1, got {value}")
        for name in ("lr", "lr_second", "anchor_weight"):
            value = getattr(self, name)
            if value is not None and not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"{_flag(name)} must be a positive number, got {value}")
        for name in ("w_h", "w_sds", "region_radius"):
            value = getattr(self, name)
            if value is not None and not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"{_flag(name)} must be a finite number >= 0, got {value}")
        if self.sds_t_max is not None and not 0 < self.sds_t_max <= 1:
            raise ConfigError(f"{_flag('sds_t_max')} must lie in (0, 1] (a fraction of the prior's timesteps), "
                              f"got {self.sds_t_max}")
        return self

    def resolved(self, mesh: Mesh, edit: Edit) -> "DeformConfig":
        """A copy with every None replaced by its documented default for this mesh and edit."""
        self.validate()
        dim = ("2d" if mesh.is_planar else "3d") if self.dim == "auto" else self.dim
        two_d = dim == "2d"
        if self.resolution is not None:
            resolution = self.resolution
        elif self.prior == "sd":
            resolution = 512
        elif self.prior == "tiny":
            resolution = None  # twice the loaded model's image_size, set once the prior is loaded
        else:
            resolution = 256
        return dataclasses.replace(
            self,
            dim=dim,
            iters_second=self.iters_second if self.iters_second is not None else (700 if two_d else 1000),
            region_radius=self.region_radius if self.region_radius is not None else edit.region_radius,
            region_handles=self.region_handles if self.region_handles is not None else two_d,
            lora_steps=self.lora_steps if self.lora_steps is not None else (60 if two_d else 200),
            resolution=resolution,
            variant=self.variant or ("cuda_ad_rgb" if str(self.device).startswith("cuda") else "llvm_ad_rgb"),
            object_name=self.object_name or mesh.object_name or mesh.name,
        )

    @property
    def runs_second_stage(self) -> bool:
        return self.stages in ("both", "second") and self.prior != "none"

    @property
    def runs_first_stage(self) -> bool:
        return self.stages in ("both", "first") or self.prior == "none"
