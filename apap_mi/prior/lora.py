"""Instance LoRA for any diffusion UNet (Sec. 3.2): injection, the denoising-loss step, save and load.

Nothing here knows about Stable Diffusion. A prior hands in its UNet and two callables:

- ``encode(x)``: (b, 3, H, W) images in [0, 1] -> z_0 (b, C, h, w), the space the UNet denoises
  (the VAE latent for Stable Diffusion, the image itself for a pixel-space DDPM);
- ``predict_noise(z_t, t)``: (b, C, h, w), (b,) int64 -> eps_hat (b, C, h, w), the UNet with its
  conditioning (the instance prompt's text embedding, a class label, or nothing) bound in.

LoRA (Hu et al. 2022) adds W + (alpha / r) B A to each targeted linear layer, A ~ N(0, 1/r), B = 0, so the
adapted model starts equal to the base one. Only A and B are trained and saved.

On disk an adapter is a directory in the diffusers LoRA layout, which ``pipeline.load_lora_weights(dir)``
reads: ``pytorch_lora_weights.safetensors`` with keys ``{prefix}.{module}.lora_A.weight`` /
``lora_B.weight`` (prefix "unet"), the peft ``LoraConfig`` in the safetensors header under
``lora_adapter_metadata`` (as diffusers writes it), and ``metadata.json`` with ``prompt``,
``special_token`` and ``object_name`` (as the official APAP checkpoints). Loading also accepts the older
diffusers attention-processor keys (``...attn1.processor.to_q_lora.down.weight``) the official APAP
checkpoints were saved with, and ``pytorch_lora_weights.bin``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from apap_mi.prior.adapters import (  # noqa: F401  (the file layout lives there, torch-free)
    LEGACY_WEIGHTS_NAME,
    METADATA_NAME,
    WEIGHTS_NAME,
    LoRAMetadata,
    read_metadata,
)
from apap_mi.presets import LORA_BACKGROUNDS as BACKGROUNDS  # the one list of the names
from apap_mi.prior.base import composite

LORA_TARGETS = ("to_q", "to_k", "to_v", "to_out.0")
"""Every attention projection of a diffusers UNet (self- and cross-attention), as the official script."""
SCOPE_TARGETS = {"attention": LORA_TARGETS, "attention+resnets": LORA_TARGETS + ("conv1", "conv2")}
"""The LoRA target modules of each ``DeformConfig.lora_scope`` (``apap_mi.presets.LORA_SCOPES``):
``conv1``/``conv2`` are the two convolutions of every diffusers ResNet block."""
ADAPTER_METADATA_KEY = "lora_adapter_metadata"
"""safetensors header entry where diffusers keeps the LoraConfig of each prefix."""
_CONFIG_FIELDS = ("r", "lora_alpha", "target_modules", "init_lora_weights", "lora_dropout", "bias", "use_dora",
                  "use_rslora", "rank_pattern", "alpha_pattern")


@dataclass
class LoRATrainConfig:
    """Instance adaptation settings (official APAP / diffusers DreamBooth-LoRA script defaults).

    The number of steps is not one of them: ``finetune(..., steps)`` takes it, and ``deform`` passes
    ``DeformConfig.lora_steps`` (filled from :mod:`apap_mi.presets`)."""

    rank: int = 16
    """r of the rank decomposition (paper, supplementary Sec. B)."""
    alpha: float | None = None
    """LoRA alpha; the update is scaled by alpha / r. None -> alpha = r (scale 1, as the official script)."""
    target_modules: tuple[str, ...] = LORA_TARGETS
    """Module names (suffixes) that receive LoRA."""
    learning_rate: float = 5e-4
    """AdamW learning rate, constant schedule, no warm-up."""
    batch_size: int = 2
    """Training images per step, drawn without replacement within an epoch (fewer if fewer images)."""
    weight_decay: float = 1e-2
    """AdamW weight decay (the script's default)."""
    max_grad_norm: float = 1.0
    """Gradient norm clipping of the LoRA parameters (the script's default)."""
    background: str = "random"
    """What the renders are composited over at each step: 'random' (one uniform random colour per image
    and step, as SDS sees them) or 'white' (the released code's images, pre-rendered on white);
    ``deform`` sets it from ``DeformConfig.lora_background``."""

    def __post_init__(self) -> None:
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {self.background!r}")
        if self.rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {self.rank}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.target_modules:
            raise ValueError("target_modules is empty: name the linear layers that receive LoRA, e.g. ('to_q', 'to_k')")


# ---------------------------------------------------------------------------------------------
# injection


def matching_modules(model: torch.nn.Module, target_modules: Sequence[str]) -> list[str]:
    """Names of the ``nn.Linear`` modules of ``model`` whose name is, or ends with ``.``, a target."""
    names = []
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.Linear) and any(name == t or name.endswith("." + t) for t in target_modules):
            names.append(name)
    return names


def inject_lora(
    model: torch.nn.Module,
    rank: int = 16,
    target_modules: Sequence[str] = LORA_TARGETS,
    alpha: float | None = None,
    adapter_name: str = "default",
    generator: torch.Generator | None = None,
):
    """Freeze ``model`` and add trainable LoRA (A ~ N(0, 1/r), B = 0) to the target linear layers.

    The LoRA parameters are kept in float32 whatever the model's dtype, so fp16 models train stably.
    peft draws A from torch's global generator; with ``generator`` it is seeded from that generator
    (and the global state left as it was), so that a seeded run adapts the same way every time.
    Returns the peft ``LoraConfig`` used.
    """
    from peft import LoraConfig, inject_adapter_in_model

    if has_lora(model):
        raise ValueError(f"{type(model).__name__} already has LoRA layers; build a fresh model to inject new ones")
    found = matching_modules(model, target_modules)
    if not found:
        raise ValueError(
            f"no nn.Linear of {type(model).__name__} is named {tuple(target_modules)} (or ends with one); "
            "does the UNet have attention blocks? Check the names with model.named_modules()"
        )
    config = LoraConfig(
        r=rank,
        lora_alpha=rank if alpha is None else alpha,
        init_lora_weights="gaussian",
        target_modules=list(target_modules),
    )
    model.requires_grad_(False)
    if generator is None:
        inject_adapter_in_model(config, model, adapter_name=adapter_name)
    else:
        seed = int(torch.randint(2**31 - 1, (1,), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            inject_adapter_in_model(config, model, adapter_name=adapter_name)
    for p in lora_parameters(model):
        p.data = p.data.float()
        p.requires_grad_(True)
    return config


def has_lora(model: torch.nn.Module) -> bool:
    return any(".lora_A." in name for name, _ in model.named_parameters())


@contextlib.contextmanager
def adapters_disabled(model: torch.nn.Module):
    """Within the block, ``model`` computes as without its LoRA layers (peft's switch; the weights stay)."""
    from peft.tuners.tuners_utils import BaseTunerLayer

    layers = [m for m in model.modules() if isinstance(m, BaseTunerLayer) and not m.disable_adapters]
    for m in layers:
        m.enable_adapters(False)
    try:
        yield model
    finally:
        for m in layers:
            m.enable_adapters(True)


def merged_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of ``model`` with every LoRA update folded into its base weights (W + (alpha/r) B A; peft's
    ``merge``): it computes what ``model`` does, up to float rounding, with the cost of the model without
    LoRA. ``model`` itself is left as it is."""
    import copy

    from peft.tuners.tuners_utils import BaseTunerLayer

    merged = copy.deepcopy(model)
    for m in merged.modules():
        if isinstance(m, BaseTunerLayer) and not m.merged:
            m.merge()
    return merged


def lora_parameters(model: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The A and B matrices of every LoRA layer of ``model`` (the only trainable tensors after injection)."""
    return [p for name, p in model.named_parameters() if ".lora_A." in name or ".lora_B." in name]


def lora_state_dict(model: torch.nn.Module, adapter_name: str = "default") -> dict[str, torch.Tensor]:
    """``{module}.lora_A.weight`` / ``lora_B.weight`` -> tensor (peft keys, adapter name removed)."""
    from peft import get_peft_model_state_dict

    return get_peft_model_state_dict(model, adapter_name=adapter_name)


# ---------------------------------------------------------------------------------------------
# the denoising loss of Sec. 3.2 and one training step


def noisy_sample(z0: torch.Tensor, eps: torch.Tensor, alpha_bar_t: torch.Tensor) -> torch.Tensor:
    """z_t = sqrt(alpha_bar_t) z_0 + sqrt(1 - alpha_bar_t) eps, for (b, C, h, w) z0/eps and (b,) alpha_bar_t."""
    a = alpha_bar_t.to(z0.dtype).view(-1, *([1] * (z0.dim() - 1)))
    return a.sqrt() * z0 + (1.0 - a).sqrt() * eps


def denoising_loss(
    predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    z0: torch.Tensor,
    alphas_cumprod: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """L = E_{t, eps} ||eps_hat(z_t; y, t) - eps||^2 (Sec. 3.2, Eqn. 7), one sample of (t, eps) per item, mean-reduced.

    z0: (b, C, h, w); alphas_cumprod: (T,) of the training schedule; t ~ U{0, ..., T-1} as in training.
    Random draws, in this order: t (b,), eps (b, C, h, w), on the generator's device.
    """
    from diffusers.utils.torch_utils import randn_tensor

    T = alphas_cumprod.shape[0]
    gen_device = generator.device if generator is not None else z0.device
    t = torch.randint(0, T, (z0.shape[0],), generator=generator, device=gen_device).to(z0.device)
    eps = randn_tensor(z0.shape, generator=generator, device=z0.device, dtype=z0.dtype)
    z_t = noisy_sample(z0, eps, alphas_cumprod.to(z0.device)[t])
    eps_hat = predict_noise(z_t, t)
    return torch.nn.functional.mse_loss(eps_hat.float(), eps.float(), reduction="mean")


def make_optimizer(params: Sequence[torch.nn.Parameter], cfg: LoRATrainConfig) -> torch.optim.Optimizer:
    """AdamW at a constant learning rate (the official script's schedule is 'constant', no warm-up)."""
    if not params:
        raise ValueError("no LoRA parameters to optimise: call inject_lora(model) first")
    return torch.optim.AdamW(params, lr=cfg.learning_rate, betas=(0.9, 0.999), weight_decay=cfg.weight_decay, eps=1e-8)


def lora_step(
    predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    z0: torch.Tensor,
    alphas_cumprod: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    max_grad_norm: float | None = 1.0,
    generator: torch.Generator | None = None,
) -> float:
    """One optimiser step on the denoising loss of the batch ``z0``; returns the loss before the step."""
    optimizer.zero_grad(set_to_none=True)
    loss = denoising_loss(predict_noise, z0, alphas_cumprod, generator)
    loss.backward()
    if max_grad_norm is not None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()
    return float(loss.detach())


def batch_schedule(n: int, batch_size: int, steps: int, generator: torch.Generator | None = None) -> list[torch.Tensor]:
    """Image indices per step, as a shuffled data loader: each epoch a new permutation of range(n), cut
    into batches of ``batch_size`` (the last batch of an epoch may be smaller; n = 1 gives batches of 1)."""
    batches: list[torch.Tensor] = []
    while len(batches) < steps:
        perm = torch.randperm(n, generator=generator)
        batches.extend(perm[i : i + batch_size] for i in range(0, n, batch_size))
    return batches[:steps]


def finetune_lora(
    model: torch.nn.Module,
    encode: Callable[[torch.Tensor], torch.Tensor],
    predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    images: torch.Tensor,
    masks: torch.Tensor,
    alphas_cumprod: torch.Tensor,
    cfg: LoRATrainConfig,
    steps: int,
    generator: torch.Generator | None = None,
    progress: bool = True,
) -> list[float]:
    """DreamBooth-style instance adaptation: ``steps`` LoRA steps on renders over ``cfg.background``.

    images (N, 3, H, W) in [0, 1] rendered over black, masks (N, 1, H, W) their coverage. At each step a
    batch is drawn (``batch_schedule``), composited over one uniform random colour per image (or white,
    ``cfg.background``), encoded (no gradient) and used for one ``lora_step``. ``model`` must already
    carry LoRA (``inject_lora``). Returns the loss of every step.
    """
    check_training_images(images, masks)
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    params = lora_parameters(model)
    optimizer = make_optimizer(params, cfg)
    gen_device = generator.device if generator is not None else images.device
    losses = []
    iterator = batch_schedule(images.shape[0], cfg.batch_size, steps, generator)
    if progress:
        from apap_mi.progress import progress_bar

        iterator = progress_bar(iterator, total=steps, desc="LoRA", unit="step")
    for idx in iterator:
        idx = idx.to(images.device)
        background = torch.rand(len(idx), 3, generator=generator, device=gen_device).to(images.device)
        if cfg.background == "white":  # drawn all the same, so the other draws do not depend on it
            background = torch.ones_like(background)
        with torch.no_grad():
            z0 = encode(composite(images[idx], masks[idx], background))
        losses.append(lora_step(predict_noise, z0, alphas_cumprod, optimizer, cfg.max_grad_norm, generator))
        if progress:
            iterator.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
    return losses


def check_training_images(images: torch.Tensor, masks: torch.Tensor) -> None:
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
    if masks.shape != (images.shape[0], 1, *images.shape[2:]):
        raise ValueError(f"masks must be (N, 1, H, W) = {(images.shape[0], 1, *images.shape[2:])}, got {tuple(masks.shape)}")
    if images.shape[0] == 0:
        raise ValueError("no training images")


# ---------------------------------------------------------------------------------------------
# save and load


def save_lora(
    model: torch.nn.Module,
    directory: str | Path,
    metadata: LoRAMetadata | None = None,
    prefix: str = "unet",
    adapter_name: str = "default",
) -> Path:
    """Write ``model``'s LoRA to ``directory`` (diffusers layout + ``metadata.json``); returns the weights file."""
    import safetensors.torch

    if not has_lora(model):
        raise ValueError(f"{type(model).__name__} has no LoRA layers to save")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = {f"{prefix}.{k}": v.detach().to("cpu").contiguous() for k, v in lora_state_dict(model, adapter_name).items()}
    config = model.peft_config[adapter_name].to_dict()
    # only the fields that define the layers, so that any peft version can rebuild the config
    config = {f"{prefix}.{k}": (sorted(v) if isinstance(v, set) else v) for k, v in config.items() if k in _CONFIG_FIELDS}
    header = {"format": "pt", ADAPTER_METADATA_KEY: json.dumps(config, indent=2, sort_keys=True)}
    path = directory / WEIGHTS_NAME
    safetensors.torch.save_file(weights, str(path), metadata=header)
    if metadata is not None:
        (directory / METADATA_NAME).write_text(json.dumps(asdict(metadata), indent=4))
    return path


class _readable:
    """Turns any failure to parse a weights file (pickle, safetensors or JSON header errors) into a
    ValueError naming the file."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is not None and not isinstance(exc, (KeyboardInterrupt, MemoryError)):
            import pickle

            # torch's weights-only unpickler suggests weights_only=False, which would run pickled code
            lines = str(exc).strip().splitlines() or [""]
            first = "" if isinstance(exc, pickle.UnpicklingError) else f": {lines[0][:200]}"
            raise ValueError(f"{self.path} cannot be read as LoRA weights ({type(exc).__name__}{first}); "
                             "is it a damaged or partial download?") from exc
        return False


def read_lora(directory: str | Path, prefix: str = "unet") -> tuple[dict[str, torch.Tensor], dict | None]:
    """(peft-format state dict for the ``prefix`` model, its LoraConfig fields from the header or None)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"LoRA directory {directory} does not exist")
    header: dict | None = None
    if (directory / WEIGHTS_NAME).is_file():
        import safetensors

        with _readable(directory / WEIGHTS_NAME):
            with safetensors.safe_open(str(directory / WEIGHTS_NAME), framework="pt") as f:
                raw = {k: f.get_tensor(k) for k in f.keys()}
                meta = f.metadata() or {}
            if ADAPTER_METADATA_KEY in meta:
                header = json.loads(meta[ADAPTER_METADATA_KEY])
    elif (directory / LEGACY_WEIGHTS_NAME).is_file():
        with _readable(directory / LEGACY_WEIGHTS_NAME):
            raw = torch.load(directory / LEGACY_WEIGHTS_NAME, map_location="cpu", weights_only=True)
        if not isinstance(raw, dict) or not all(isinstance(v, torch.Tensor) for v in raw.values()):
            raise ValueError(f"{directory / LEGACY_WEIGHTS_NAME} holds no dict of tensors; not a LoRA weights file")
    else:
        present = sorted(p.name for p in directory.iterdir())
        raise FileNotFoundError(
            f"{directory} holds no {WEIGHTS_NAME} (or {LEGACY_WEIGHTS_NAME}); it contains {present}. "
            "Point to a directory written by save_lora / the diffusers DreamBooth-LoRA script."
        )
    state = {k[len(prefix) + 1 :]: v for k, v in raw.items() if k.startswith(prefix + ".")}
    if not state:
        raise ValueError(
            f"{directory}: no weights under '{prefix}.' (keys start with {sorted({k.split('.')[0] for k in raw})}); "
            "text-encoder-only or non-diffusers (kohya) LoRA files are not supported"
        )
    if not any(".lora_A." in k for k in state):
        from diffusers.utils import convert_unet_state_dict_to_peft

        # older diffusers attention-processor names: '...attn1.processor.to_q_lora.down.weight'
        state = convert_unet_state_dict_to_peft(state)
    odd = [k for k in state if ".lora_A." not in k and ".lora_B." not in k]
    if odd:
        raise ValueError(f"{directory}: keys that are not LoRA A/B matrices, e.g. {odd[:3]}; unsupported LoRA layout")
    if header is not None:
        header = {k[len(prefix) + 1 :]: v for k, v in header.items() if k.startswith(prefix + ".")} or None
    return state, header


def _config_from_state(state: dict[str, torch.Tensor], header: dict | None):
    """The LoraConfig of a saved adapter: the header's when present, else the rank from the shapes, alpha = r."""
    from peft import LoraConfig

    if header is not None:
        return LoraConfig(**{k: v for k, v in header.items() if k in _CONFIG_FIELDS})
    ranks = {k.rsplit(".lora_A.", 1)[0]: v.shape[0] for k, v in state.items() if ".lora_A." in k}
    if len(set(ranks.values())) != 1:
        raise ValueError(f"LoRA layers of different ranks {sorted(set(ranks.values()))} are not supported")
    r = next(iter(ranks.values()))
    # the official checkpoints store no alphas: the update is B A unscaled, i.e. alpha = r
    return LoraConfig(r=r, lora_alpha=r, target_modules=sorted(ranks))


def load_lora(model: torch.nn.Module, directory: str | Path, prefix: str = "unet", adapter_name: str = "default") -> LoRAMetadata | None:
    """Load an adapter directory into ``model`` (injecting LoRA if it has none); returns its metadata.json.

    If ``model`` already carries LoRA (e.g. after training), the saved weights must fit those layers.
    """
    from peft import inject_adapter_in_model, set_peft_model_state_dict

    state, header = read_lora(directory, prefix)
    modules = sorted({k.rsplit(".lora_", 1)[0] for k in state})
    names = {name for name, _ in model.named_modules()}
    missing_modules = [m for m in modules if m not in names]
    if missing_modules:
        raise ValueError(
            f"{directory}: LoRA for modules that {type(model).__name__} does not have, e.g. {missing_modules[:3]}; "
            "was it trained for another model architecture?"
        )
    if has_lora(model):
        current = set(lora_state_dict(model, adapter_name))
        if current != set(state):
            raise ValueError(
                f"{directory}: its LoRA layers differ from the ones already in the model "
                f"({len(state)} vs {len(current)} tensors); load it into a prior without an adapter"
            )
    else:
        config = _config_from_state(state, header)
        model.requires_grad_(False)
        inject_adapter_in_model(config, model, adapter_name=adapter_name)
    reference = lora_state_dict(model, adapter_name)
    for k, v in state.items():
        if v.shape != reference[k].shape:
            raise ValueError(f"{directory}: {k} has shape {tuple(v.shape)}, the model expects {tuple(reference[k].shape)}")
    state = {k: v.to(dtype=torch.float32) for k, v in state.items()}
    result = set_peft_model_state_dict(model, state, adapter_name=adapter_name)
    unexpected = [k for k in result.unexpected_keys if ".lora_" in k]
    if unexpected:
        raise ValueError(f"{directory}: weights that found no LoRA layer, e.g. {unexpected[:3]}")
    for p in lora_parameters(model):
        p.data = p.data.float()
        p.requires_grad_(True)
    return read_metadata(directory)
