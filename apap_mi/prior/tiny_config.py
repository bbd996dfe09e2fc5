"""Configurations of the embedded DDPM prior: its architecture (:class:`TinyPriorConfig`, saved as
``config.json`` beside the weights) and its training (:class:`TrainConfig`, ``apap-mi train-prior``).

Plain dataclasses with no torch or diffusers import, so the command line can show their defaults
without loading the model libraries.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass
class TinyPriorConfig:
    """Architecture, noise schedule and class list of the embedded DDPM (saved as ``config.json``)."""

    categories: tuple[str, ...] = ("object",)
    """Category names; class i is categories[i], class len(categories) is the null (unconditional) class."""
    image_size: int = 48
    """Square resolution the model works at; renders are resized to it (antialiased). Small, so that
    the model trains on a CPU (the shipped model's training time: ``experiments/results/prior_report.md``)."""
    block_out_channels: tuple[int, ...] = (16, 32, 64, 128)
    """UNet channel widths per resolution level (each level halves the resolution)."""
    layers_per_block: int = 1
    """ResNet blocks per level."""
    attention_levels: int = 1
    """How many of the lowest-resolution levels carry self-attention (the LoRA targets of Sec. 3.2)."""
    attention_head_dim: int = 16
    """Channels per attention head."""
    norm_num_groups: int = 8
    """GroupNorm groups; must divide every entry of block_out_channels."""
    num_train_timesteps: int = 1000
    """DDPM timesteps T."""
    beta_schedule: str = "squaredcos_cap_v2"
    """Noise schedule; the cosine schedule spends fewer steps on pure noise, which matters at low resolution."""

    def __post_init__(self) -> None:
        self.categories = tuple(self.categories)
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if len(self.categories) == 0:
            raise ValueError("TinyPriorConfig.categories is empty: give at least one category name")
        if len(set(self.categories)) != len(self.categories):
            raise ValueError(f"TinyPriorConfig.categories has duplicates: {self.categories}")
        levels = len(self.block_out_channels)
        if not 1 <= self.attention_levels <= levels:
            raise ValueError(f"attention_levels must be in [1, {levels}], got {self.attention_levels}")
        if self.image_size % (2 ** (levels - 1)) != 0:
            raise ValueError(
                f"image_size {self.image_size} must be divisible by 2^{levels - 1} (one halving per level "
                f"after the first for block_out_channels={self.block_out_channels})"
            )
        bad = [c for c in self.block_out_channels if c % self.norm_num_groups or c % self.attention_head_dim]
        if bad:
            raise ValueError(
                f"channel widths {bad} are not divisible by norm_num_groups={self.norm_num_groups} "
                f"and attention_head_dim={self.attention_head_dim}"
            )

    @property
    def null_class(self) -> int:
        """Index of the unconditional class (the CFG 'empty prompt')."""
        return len(self.categories)

    def unet_kwargs(self) -> dict:
        """Keyword arguments of diffusers.UNet2DModel for this configuration."""
        levels = len(self.block_out_channels)
        plain = levels - self.attention_levels
        down = ("DownBlock2D",) * plain + ("AttnDownBlock2D",) * self.attention_levels
        up = ("AttnUpBlock2D",) * self.attention_levels + ("UpBlock2D",) * plain
        return dict(
            sample_size=self.image_size,
            in_channels=3,
            out_channels=3,
            block_out_channels=self.block_out_channels,
            layers_per_block=self.layers_per_block,
            down_block_types=down,
            up_block_types=up,
            attention_head_dim=self.attention_head_dim,
            norm_num_groups=self.norm_num_groups,
            num_class_embeds=len(self.categories) + 1,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["categories"] = list(self.categories)
        d["block_out_channels"] = list(self.block_out_channels)
        return d

    @staticmethod
    def from_dict(d: dict) -> "TinyPriorConfig":
        names = {f.name for f in fields(TinyPriorConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TinyPriorConfig fields {sorted(unknown)} (file written by a newer version?)")
        return TinyPriorConfig(**d)


@dataclass
class TrainConfig:
    """Optimisation settings of ``apap-mi train-prior``."""

    steps: int = 7000
    """Optimiser steps (batch_size images each)."""
    batch_size: int = 32
    """Images per step."""
    lr: float = 1e-3
    """Peak AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_steps: int = 200
    """Linear learning-rate warm-up; then cosine decay to lr * final_lr_fraction."""
    final_lr_fraction: float = 0.1
    """Learning rate at the last step, relative to lr."""
    ema_decay: float = 0.999
    """EMA decay of the shipped weights (ramped up as (1 + k) / (10 + k) early on); 0 disables EMA."""
    class_dropout: float = 0.1
    """Probability that a training label is replaced by the null class (CFG training)."""
    flip: bool = True
    """Random horizontal flips."""
    grad_clip_norm: float = 1.0
    """Gradient-norm clip per step."""
    checkpoint_every: int = 250
    """Steps between checkpoints, held-out evaluations, loss-curve and sample-grid updates."""
    eval_timesteps: tuple[int, ...] = (50, 200, 400, 600, 800, 950)
    """Fixed timesteps of the held-out evaluation (each image at each t, fixed noise)."""
    eval_images: int = 256
    """At most this many images from each evaluation set (train subset and held-out)."""
    seed: int = 0
    """Seed of initialisation, batches, noise, backgrounds and flips."""
