"""Stable Diffusion pipelines with random weights, built from configs in code (nothing is downloaded).

``save_pipeline(directory, tiny_configs())`` writes a diffusers directory (``model_index.json``, ``unet/``,
``vae/``, ``text_encoder/``, ``tokenizer/``, ``scheduler/``) that loads exactly like a downloaded
``stabilityai/stable-diffusion-2-1-base``: the tests' SD pipeline. ``sd21_base_configs()`` has the real
model's layer sizes, for timing (``experiments/bench_prior.py``).

The tokenizer is a real CLIP byte-level BPE tokenizer with a minimal vocabulary: the 256 byte symbols,
each also as an end-of-word symbol, and the two special tokens, with no merges, so every word is spelled
out character by character. That is enough for prompts to reach the text encoder as distinct token ids.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

# The scheduler of SD 2.1-base (scaled-linear betas over 1000 steps, epsilon prediction).
SD21_SCHEDULER = dict(
    num_train_timesteps=1000,
    beta_start=0.00085,
    beta_end=0.012,
    beta_schedule="scaled_linear",
    clip_sample=False,
    set_alpha_to_one=False,
    steps_offset=1,
    prediction_type="epsilon",
)


@dataclass
class PipelineConfigs:
    """Constructor arguments of the three networks (diffusers / transformers config fields)."""

    unet: dict
    vae: dict
    text_encoder: dict
    scheduler: dict = field(default_factory=lambda: dict(SD21_SCHEDULER))


def tiny_configs() -> PipelineConfigs:
    """A pipeline that runs in well under a second on a CPU: 16x16 latents, 32x32 images (VAE factor 2)."""
    return PipelineConfigs(
        unet=dict(
            sample_size=16,
            in_channels=4,
            out_channels=4,
            block_out_channels=(16, 32),
            layers_per_block=1,
            down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=16,
            attention_head_dim=4,
            norm_num_groups=8,
            use_linear_projection=True,
        ),
        vae=dict(
            in_channels=3,
            out_channels=3,
            block_out_channels=(8, 16),
            down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
            up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"),
            latent_channels=4,
            norm_num_groups=4,
            layers_per_block=1,
            sample_size=32,
        ),
        text_encoder=dict(
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            max_position_embeddings=77,
            projection_dim=16,
        ),
    )


def sd21_base_configs() -> PipelineConfigs:
    """The layer sizes of stabilityai/stable-diffusion-2-1-base (64x64 latents, 512x512 images, OpenCLIP-H text)."""
    return PipelineConfigs(
        unet=dict(
            sample_size=64,
            in_channels=4,
            out_channels=4,
            block_out_channels=(320, 640, 1280, 1280),
            layers_per_block=2,
            down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=1024,
            attention_head_dim=(5, 10, 20, 20),
            use_linear_projection=True,
            norm_num_groups=32,
        ),
        vae=dict(
            in_channels=3,
            out_channels=3,
            block_out_channels=(128, 256, 512, 512),
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            latent_channels=4,
            layers_per_block=2,
            norm_num_groups=32,
            sample_size=768,
            scaling_factor=0.18215,
        ),
        text_encoder=dict(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=23,
            num_attention_heads=16,
            max_position_embeddings=77,
            hidden_act="gelu",
            projection_dim=512,
        ),
    )


def write_tokenizer_files(directory: str | Path) -> Path:
    """vocab.json + merges.txt of a byte-level CLIP BPE with single-symbol tokens only; returns the folder."""
    from tokenizers.pre_tokenizers import ByteLevel

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    symbols = sorted(ByteLevel.alphabet())
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for s in symbols:
        vocab[s] = len(vocab)
    for s in symbols:
        vocab[s + "</w>"] = len(vocab)
    (directory / "vocab.json").write_text(json.dumps(vocab, ensure_ascii=False), encoding="utf-8")
    (directory / "merges.txt").write_text("#version: 0.2\n", encoding="utf-8")
    return directory


def build_tokenizer(directory: str | Path):
    from transformers import CLIPTokenizer

    write_tokenizer_files(directory)
    return CLIPTokenizer.from_pretrained(str(directory), model_max_length=77)


def build_pipeline(configs: PipelineConfigs, scratch: str | Path, seed: int = 0):
    """A StableDiffusionPipeline with random (seeded) weights; ``scratch`` holds the tokenizer files."""
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    tokenizer = build_tokenizer(Path(scratch) / "tokenizer_files")
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(**configs.unet)
    vae = AutoencoderKL(**configs.vae)
    text_config = CLIPTextConfig(
        vocab_size=len(tokenizer),
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
        **configs.text_encoder,
    )
    text_encoder = CLIPTextModel(text_config)
    scheduler = DDIMScheduler(**configs.scheduler)
    return StableDiffusionPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )


def save_pipeline(directory: str | Path, configs: PipelineConfigs | None = None, seed: int = 0) -> Path:
    """``build_pipeline(...).save_pretrained(directory)``; returns the directory."""
    directory = Path(directory)
    pipe = build_pipeline(configs or tiny_configs(), directory.parent / f".{directory.name}-scratch", seed=seed)
    pipe.save_pretrained(str(directory))
    return directory
