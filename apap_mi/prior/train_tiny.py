"""Training data and training loop of the embedded prior (:mod:`apap_mi.prior.tiny`).

Data: unlit renders of APAP-Synth family samples in the looks and camera views the optimiser uses
(2D: the side view of the planar 2D mesh from the '2d' rig; 3D: the four canonical views of the 3D
mesh from the '3d' rig), rendered forward only, over black, with their coverage masks, so a random
background colour is composited at every step (as the optimiser does). Cached as ``.npz``.

Training: the DDPM epsilon loss with AdamW, linear warm-up then cosine decay, an EMA of the weights
(the EMA is what ships), horizontal flips, and class dropout to the null class for classifier-free
guidance. Checkpoints hold everything needed to resume bit-for-bit (weights, EMA, optimiser, RNG).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
import torch.nn.functional as F_nn

from apap_mi.prior.tiny import add_noise, build_scheduler, build_unet, save_tiny
from apap_mi.prior.tiny_config import TinyPriorConfig, TrainConfig
from apap_mi.synth.benchmark import REFERENCE_SEEDS, TRAIN_SEEDS  # the seed splits are defined there

CHECKPOINT_FILE = "checkpoint.pt"


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------
@dataclass
class RenderSet:
    """Renders over black with coverage masks, ready to composite.

    images: (N, S, S, 3) uint8; masks: (N, S, S) uint8 (255 = covered); labels: (N,) int64 class
    index into ``categories``; seeds, views: (N,) int64; kinds: (N,) '2d' or '3d'.
    """

    images: np.ndarray
    masks: np.ndarray
    labels: np.ndarray
    seeds: np.ndarray
    views: np.ndarray
    kinds: np.ndarray
    categories: tuple[str, ...]

    def __post_init__(self) -> None:
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"images must be (N, S, S, 3) uint8, got {self.images.shape} {self.images.dtype}")
        if self.masks.shape != self.images.shape[:3]:
            raise ValueError(f"masks {self.masks.shape} do not match images {self.images.shape}")
        for name in ("labels", "seeds", "views", "kinds"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} images")
        if n and (self.labels.min() < 0 or self.labels.max() >= len(self.categories)):
            raise ValueError(f"labels out of range for {len(self.categories)} categories")
        self.categories = tuple(self.categories)

    @property
    def image_size(self) -> int:
        return int(self.images.shape[1])

    def __len__(self) -> int:
        return len(self.images)

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp, images=self.images, masks=self.masks, labels=self.labels, seeds=self.seeds,
            views=self.views, kinds=self.kinds.astype("U2"), categories=np.array(self.categories),
        )
        tmp.replace(path)

    @staticmethod
    def load(path: str | Path) -> "RenderSet":
        with np.load(path) as z:
            return RenderSet(
                images=z["images"], masks=z["masks"], labels=z["labels"].astype(np.int64),
                seeds=z["seeds"].astype(np.int64), views=z["views"].astype(np.int64),
                kinds=z["kinds"], categories=tuple(str(c) for c in z["categories"]),
            )

    def subset(self, index: np.ndarray) -> "RenderSet":
        return RenderSet(self.images[index], self.masks[index], self.labels[index], self.seeds[index],
                         self.views[index], self.kinds[index], self.categories)


def downsample(rgb: torch.Tensor, mask: torch.Tensor, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) and (H, W) float renders -> (size, size, 3), (size, size) uint8, antialiased.

    Uses the same bilinear antialiased resize as the prior applies to the optimiser's renders.
    """
    x = torch.cat([rgb.permute(2, 0, 1), mask[None]], dim=0)[None].float()
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F_nn.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    x = (x[0].clamp(0, 1) * 255.0).round().to(torch.uint8)
    return x[:3].permute(1, 2, 0).numpy(), x[3].numpy()


RenderFn = Callable[[str, int], list[tuple[str, int, torch.Tensor, torch.Tensor]]]
"""render(category, seed) -> [(kind, view, rgb (H,W,3), mask (H,W)), ...]."""


def parts_mesh(family, params):
    """The parts of build(θ) as one mesh of separate closed pieces, part colours, in build(θ)'s frame.

    Shows the same solid as ``family.build(params)`` from every view (visible surfaces of overlapping
    closed parts are those of their union) without the isotropic remeshing, which costs most of a
    build and changes only the tessellation (plus a bevel of about one remeshing edge length on
    sharp corners), so rendering training data takes less time per shape.
    """
    from apap_mi.geometry.mesh import unit_box

    parts = family.parts(params)
    Vs, Fs, labels, offset = [], [], [], 0
    for i, part in enumerate(parts):
        m = part.solid.to_mesh()
        V = np.asarray(m.vert_properties, dtype=np.float64)[:, :3]
        Vs.append(V)
        Fs.append(np.asarray(m.tri_verts, dtype=np.int64) + offset)
        labels.append(np.full(len(V), i))
        offset += len(V)
    V = np.concatenate(Vs)
    return family.mesh_from_raw(V, np.concatenate(Fs), np.concatenate(labels), parts, unit_box(V))


def synth_renderer(resolution: int, spp: int, kinds: tuple[str, ...] = ("2d", "3d"), exact: bool = True) -> RenderFn:
    """Renders of one APAP-Synth sample as the optimiser sees it: unlit, forward only.

    '2d': the planar 2D version (:func:`apap_mi.synth.planar_from_mesh`) from the '2d' rig (one
    view); '3d': the 3D mesh from the four canonical views of the '3d' rig. ``exact`` renders
    ``family.build(θ)`` itself (what the optimiser deforms); otherwise :func:`parts_mesh`, and the
    2D mesh with 800 outline/interior vertices and a 256 px texture (enough for renders of
    ``resolution`` <= 256; the outline is resampled either way).
    """
    from apap_mi import synth
    from apap_mi.render import Renderer

    for k in kinds:
        if k not in ("2d", "3d"):
            raise ValueError(f"kinds must be '2d' and/or '3d', got {k!r}")
    planar_cfg = synth.PlanarConfig() if exact else synth.PlanarConfig(n_vertices=800, texture_resolution=256)

    def render(category: str, seed: int):
        family = synth.family(category)
        params = family.sample(seed)
        mesh3d = family.build(params) if exact else parts_mesh(family, params)
        out = []
        for kind in kinds:
            mesh = mesh3d if kind == "3d" else synth.planar_from_mesh(mesh3d, None, planar_cfg).mesh
            renderer = Renderer(mesh, views=kind, resolution=resolution, spp=spp, look="unlit")
            V = torch.as_tensor(mesh.V, dtype=torch.float32)
            with torch.no_grad():
                for view in range(renderer.num_views):
                    rgb, mask = renderer(V, view=view, seed=seed, need_mask=True)
                    out.append((kind, view, rgb, mask))
        return out

    return render


def generate_renders(
    categories: Iterable[str],
    seeds: Iterable[int],
    render: RenderFn,
    image_size: int,
    progress: bool = True,
) -> RenderSet:
    """Render every (category, seed) with ``render`` and downsample to ``image_size``.

    A seed whose shape cannot be built (:class:`apap_mi.synth.BuildError`, or a side view that
    cannot be triangulated) is skipped and named on stderr, so one bad sample does not lose a
    long rendering run.
    """
    import sys

    from apap_mi.progress import progress_bar

    from apap_mi.synth import BuildError

    categories = tuple(categories)
    seeds = list(seeds)
    images, masks, labels, seed_col, views, kinds = [], [], [], [], [], []
    jobs = [(c, s) for c in range(len(categories)) for s in seeds]
    for c, s in progress_bar(jobs, desc="rendering", disable=not progress):
        try:
            views_of_sample = render(categories[c], s)
        except (BuildError, ValueError) as exc:
            print(f"[apap-mi] skipped {categories[c]} seed {s}: {exc}", file=sys.stderr)
            continue
        for kind, view, rgb, mask in views_of_sample:
            im, m = downsample(rgb, mask, image_size)
            images.append(im), masks.append(m), labels.append(c), seed_col.append(s)
            views.append(view), kinds.append(kind)
    S = image_size
    return RenderSet(
        images=np.stack(images) if images else np.zeros((0, S, S, 3), np.uint8),
        masks=np.stack(masks) if masks else np.zeros((0, S, S), np.uint8),
        labels=np.array(labels, np.int64), seeds=np.array(seed_col, np.int64), views=np.array(views, np.int64),
        kinds=np.array(kinds, dtype="U2"), categories=categories,
    )


def composite_batch(
    images: torch.Tensor, masks: torch.Tensor, generator: torch.Generator, flip: bool
) -> torch.Tensor:
    """uint8 (B,S,S,3) renders + (B,S,S) masks -> (B,3,S,S) in [-1,1] over random background colours.

    The background is uniform in RGB per image; with ``flip`` each image is mirrored left-right with
    probability 1/2 (side views of these objects are plausible either way round).
    """
    rgb = images.permute(0, 3, 1, 2).float() / 255.0
    m = masks[:, None].float() / 255.0
    bg = torch.rand((rgb.shape[0], 3), generator=generator)
    x = rgb + (1.0 - m) * bg.view(-1, 3, 1, 1)
    if flip:
        mirror = torch.rand((rgb.shape[0],), generator=generator) < 0.5
        x = torch.where(mirror.view(-1, 1, 1, 1), x.flip(-1), x)
    return x * 2.0 - 1.0


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------
def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Learning-rate multiplier at ``step`` (0-based): warm-up then cosine to final_lr_fraction."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    p = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * p))


@torch.no_grad()
def evaluate_loss(
    unet, alphas_cumprod: torch.Tensor, data: RenderSet, timesteps: Iterable[int], max_images: int,
    seed: int = 1234, batch_size: int = 64, label: int | None = None,
) -> float:
    """Mean epsilon MSE over fixed (image, t, noise, background) tuples; comparable across runs.

    Conditional on the true label, or on class ``label`` for every image (e.g. the null class).
    Uses the first ``max_images`` of a seeded permutation of ``data``.
    """
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(data), generator=g)[:max_images].numpy()
    images = torch.from_numpy(data.images[order])
    masks = torch.from_numpy(data.masks[order])
    labels = torch.from_numpy(data.labels[order]) if label is None else torch.full((len(order),), int(label))
    device = next(unet.parameters()).device
    was_training = unet.training
    unet.eval()
    total, count = 0.0, 0
    for t in timesteps:
        for i in range(0, len(order), batch_size):
            x0 = composite_batch(images[i:i + batch_size], masks[i:i + batch_size], g, flip=False).to(device)
            eps = torch.randn(x0.shape, generator=g).to(device)
            tt = torch.full((x0.shape[0],), int(t), device=device)
            x_t = add_noise(x0, eps, alphas_cumprod.to(device)[tt])
            pred = unet(x_t, tt, class_labels=labels[i:i + batch_size].to(device)).sample
            total += F_nn.mse_loss(pred, eps, reduction="sum").item()
            count += eps.numel()
    unet.train(was_training)
    return total / max(count, 1)


@dataclass
class TrainState:
    """What a checkpoint holds besides tensors: progress and history."""

    step: int = 0
    seconds: float = 0.0
    train_loss: list[float] = field(default_factory=list)
    evals: list[dict] = field(default_factory=list)


@dataclass
class _Run:
    """What the training loop updates: the UNet, its EMA (the weights that ship), AdamW, the learning-rate
    schedule and the one generator that draws batches, class dropout, timesteps, noise, backgrounds and
    flips; with the schedule's alpha_bar (T,) on ``device``."""

    unet: torch.nn.Module
    ema: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    gen: torch.Generator
    alphas_cumprod: torch.Tensor
    device: torch.device


def train(
    out_dir: str | Path,
    data: RenderSet,
    heldout: RenderSet | None,
    model_cfg: TinyPriorConfig,
    cfg: TrainConfig,
    resume: bool = False,
    device: str | torch.device = "cpu",
    progress: bool = True,
    on_checkpoint: Callable[[int, torch.nn.Module], None] | None = None,
    stop_after: int | None = None,
    data_info: dict | None = None,
    time_limit: float | None = None,
) -> TrainState:
    """Train (or resume) the embedded prior; writes checkpoint, log, loss curve and ``final/`` to out_dir.

    ``final/`` holds the EMA weights in the layout :class:`~apap_mi.prior.tiny.TinyPrior` loads.
    ``stop_after`` ends the run after that many steps of this call (a resumable pause, for tests).
    ``on_checkpoint(step, ema_unet)`` runs after each checkpoint (e.g. to draw a sample grid).
    ``data_info`` (how the data was made) is recorded in ``final/config.json``.
    ``time_limit`` (seconds of this call) pauses the run at the first step past it, as ``stop_after``
    does: a checkpoint that ``resume`` continues (e.g. one bounded session on a borrowed GPU).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_data(data, model_cfg)
    run = _new_run(model_cfg, cfg, torch.device(device))
    state = _resume_or_begin(run, out / CHECKPOINT_FILE, model_cfg, cfg, resume)
    end = cfg.steps if stop_after is None else min(cfg.steps, state.step + stop_after)

    def checkpoint() -> None:
        _checkpoint(out, run, state, model_cfg, cfg, data, heldout)

    deadline = None if time_limit is None else time.perf_counter() + time_limit
    _optimise(run, state, data, end, model_cfg, cfg, checkpoint, on_checkpoint, progress, deadline)
    if state.step % cfg.checkpoint_every and state.step != cfg.steps:  # a pause between checkpoints
        checkpoint()
    if state.step == cfg.steps:
        save_tiny(out / "final", model_cfg, run.ema, extra=_summary(state, run.ema, cfg, data, heldout, data_info))
    return state


def _check_data(data: RenderSet, model_cfg: TinyPriorConfig) -> None:
    """Raise unless ``data`` has the model's categories and image size and at least one image."""
    if data.categories != model_cfg.categories:
        raise ValueError(f"data categories {data.categories} differ from the model's {model_cfg.categories}")
    if data.image_size != model_cfg.image_size:
        raise ValueError(f"data is {data.image_size}px but the model works at {model_cfg.image_size}px: "
                         f"regenerate the data or set image_size={data.image_size}")
    if len(data) == 0:
        raise ValueError("no training images")


def _new_run(model_cfg: TinyPriorConfig, cfg: TrainConfig, device: torch.device) -> _Run:
    """A fresh run at step 0: seeded UNet, its EMA copy, AdamW with warm-up + cosine, seeded generator."""
    unet = build_unet(model_cfg, cfg.seed).to(device).train()
    ema = build_unet(model_cfg, cfg.seed).to(device).eval()
    ema.load_state_dict(unet.state_dict())
    ema.requires_grad_(False)
    opt = torch.optim.AdamW(unet.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: lr_factor(k, cfg))
    gen = torch.Generator().manual_seed(cfg.seed)
    alphas_cumprod = build_scheduler(model_cfg).alphas_cumprod.to(device, torch.float32)
    return _Run(unet, ema, opt, sched, gen, alphas_cumprod, device)


def _resume_or_begin(run: _Run, ckpt_path: Path, model_cfg: TinyPriorConfig, cfg: TrainConfig,
                     resume: bool) -> TrainState:
    """With ``resume``, load the checkpoint into ``run`` (same settings required) and return its state;
    otherwise the state of step 0, refusing to overwrite an existing checkpoint."""
    if not resume:
        if ckpt_path.exists():
            raise FileExistsError(f"{ckpt_path} exists: pass --resume to continue it, or choose a new --out")
        return TrainState()
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}; start without --resume")
    ck = torch.load(ckpt_path, map_location=run.device, weights_only=False)
    if ck["model_config"] != model_cfg.to_dict() or ck["train_config"] != _cfg_dict(cfg):
        raise ValueError(
            f"{ckpt_path} was written with other settings; resume with the same flags or use a new --out.\n"
            f"checkpoint model: {ck['model_config']}\nnow: {model_cfg.to_dict()}\n"
            f"checkpoint train: {ck['train_config']}\nnow: {_cfg_dict(cfg)}"
        )
    run.unet.load_state_dict(ck["unet"])
    run.ema.load_state_dict(ck["ema"])
    run.opt.load_state_dict(ck["optimizer"])
    run.sched.load_state_dict(ck["lr_scheduler"])
    run.gen.set_state(ck["generator"])
    return TrainState(**ck["state"])


def _optimise(run: _Run, state: TrainState, data: RenderSet, end: int, model_cfg: TinyPriorConfig,
              cfg: TrainConfig, checkpoint: Callable[[], None],
              on_checkpoint: Callable[[int, torch.nn.Module], None] | None, progress: bool,
              deadline: float | None = None) -> None:
    """Steps from ``state.step`` up to ``end``, with a checkpoint every ``cfg.checkpoint_every`` and at the last."""
    from apap_mi.progress import progress_bar

    images, masks, labels = (torch.from_numpy(a) for a in (data.images, data.masks, data.labels))
    bar = progress_bar(total=cfg.steps, initial=state.step, desc="train-prior", disable=not progress)
    t_start = time.perf_counter() - state.seconds
    while state.step < end:
        loss = _step(run, images, masks, labels, model_cfg, cfg)
        state.step += 1
        _follow_ema(run, cfg, state.step)
        state.train_loss.append(loss)
        state.seconds = time.perf_counter() - t_start
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(state.train_loss[-50:]):.4f}", lr=f"{run.sched.get_last_lr()[0]:.1e}", refresh=False)
        if state.step % cfg.checkpoint_every == 0 or state.step == cfg.steps:
            checkpoint()
            if on_checkpoint is not None:
                on_checkpoint(state.step, run.ema)
        if deadline is not None and time.perf_counter() > deadline:
            break  # train() writes the pause checkpoint
    bar.close()


def _step(run: _Run, images: torch.Tensor, masks: torch.Tensor, labels: torch.Tensor,
          model_cfg: TinyPriorConfig, cfg: TrainConfig) -> float:
    """One AdamW step on the epsilon MSE of a random batch (composited, class dropout); the batch's loss.

    Random draws from ``run.gen``, in this order: image indices, backgrounds and flips, dropout, t, eps.
    """
    device = run.device
    idx = torch.randint(0, len(images), (cfg.batch_size,), generator=run.gen)
    x0 = composite_batch(images[idx], masks[idx], run.gen, cfg.flip).to(device)
    y = labels[idx].clone()
    y[torch.rand((cfg.batch_size,), generator=run.gen) < cfg.class_dropout] = model_cfg.null_class
    t = torch.randint(0, model_cfg.num_train_timesteps, (cfg.batch_size,), generator=run.gen)
    eps = torch.randn(x0.shape, generator=run.gen)
    x_t = add_noise(x0, eps.to(device), run.alphas_cumprod[t.to(device)])
    loss = F_nn.mse_loss(run.unet(x_t, t.to(device), class_labels=y.to(device)).sample, eps.to(device))
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(run.unet.parameters(), cfg.grad_clip_norm)
    run.opt.step()
    run.sched.step()
    return float(loss.item())


def _follow_ema(run: _Run, cfg: TrainConfig, step: int) -> None:
    """The EMA after ``step`` steps, decay min(ema_decay, (1 + k) / (10 + k)); a plain copy when ema_decay is 0."""
    if cfg.ema_decay > 0:
        _ema_update(run.ema, run.unet, min(cfg.ema_decay, (1 + step) / (10 + step)))
    else:
        run.ema.load_state_dict(run.unet.state_dict())


def _ema_update(ema, model, decay: float) -> None:
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def _summary(state: TrainState, ema: torch.nn.Module, cfg: TrainConfig, data: RenderSet,
             heldout: RenderSet | None, data_info: dict | None) -> dict:
    """What ``final/config.json`` records about the finished run."""
    summary = {
        "steps": state.step, "batch_size": cfg.batch_size, "minutes": state.seconds / 60,
        "seconds_per_step": state.seconds / max(1, state.step),
        "train_images": len(data), "heldout_images": 0 if heldout is None else len(heldout),
        "final_eval": state.evals[-1] if state.evals else None,
        "parameters": sum(p.numel() for p in ema.parameters()),
        "train_config": _cfg_dict(cfg),
        "seeds": {"train": [TRAIN_SEEDS.start, TRAIN_SEEDS.stop], "reference": [REFERENCE_SEEDS.start, REFERENCE_SEEDS.stop]},
    }
    if data_info is not None:
        summary["data"] = data_info
    return summary


def _cfg_dict(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["eval_timesteps"] = list(cfg.eval_timesteps)
    return d


def _checkpoint(out: Path, run: _Run, state: TrainState, model_cfg: TinyPriorConfig, cfg: TrainConfig,
                data: RenderSet, heldout: RenderSet | None) -> None:
    """Evaluate the EMA (once per step), write ``checkpoint.pt`` atomically, append to log.jsonl, redraw loss.png."""
    record = {"step": state.step, "minutes": state.seconds / 60,
              "train_loss_mean50": float(np.mean(state.train_loss[-50:]))}
    if not state.evals or state.evals[-1]["step"] != state.step:
        record["train_eval"] = evaluate_loss(run.ema, run.alphas_cumprod, data, cfg.eval_timesteps, cfg.eval_images)
        if heldout is not None and len(heldout):
            record["heldout_eval"] = evaluate_loss(run.ema, run.alphas_cumprod, heldout, cfg.eval_timesteps, cfg.eval_images)
        state.evals.append(record)
    ck = {
        "unet": run.unet.state_dict(), "ema": run.ema.state_dict(), "optimizer": run.opt.state_dict(),
        "lr_scheduler": run.sched.state_dict(), "generator": run.gen.get_state(), "state": asdict(state),
        "model_config": model_cfg.to_dict(), "train_config": _cfg_dict(cfg),
    }
    tmp = out / (CHECKPOINT_FILE + ".tmp")
    torch.save(ck, tmp)
    tmp.replace(out / CHECKPOINT_FILE)
    with open(out / "log.jsonl", "a") as f:
        f.write(json.dumps(state.evals[-1]) + "\n")
    plot_losses(state, out / "loss.png")


def plot_losses(state: TrainState, path: str | Path) -> None:
    """Training loss (running mean over 50 steps) and the fixed-protocol evaluations, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    losses = np.asarray(state.train_loss)
    if len(losses):
        k = min(50, len(losses))
        smooth = np.convolve(losses, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(k, len(losses) + 1), smooth, lw=1, label="train (batch, mean of 50)")
    steps = [e["step"] for e in state.evals]
    for key, label in (("train_eval", "train subset, EMA, fixed t/noise"), ("heldout_eval", "held-out, EMA, fixed t/noise")):
        pts = [(s, e[key]) for s, e in zip(steps, state.evals) if key in e]
        if pts:
            ax.plot(*zip(*pts), "o-", ms=3, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("epsilon MSE")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def image_grid(images: torch.Tensor, nrow: int, scale: int = 1, pad: int = 1) -> np.ndarray:
    """(N, 3, S, S) images in [0, 1] -> (H, W, 3) uint8 grid, ``nrow`` images per row, upscaled ``scale``x."""
    N, _, S, _ = images.shape
    rows = math.ceil(N / nrow)
    x = images.clamp(0, 1)
    if scale > 1:
        x = F_nn.interpolate(x, scale_factor=scale, mode="nearest")
    s = S * scale
    grid = torch.ones((3, rows * (s + pad) + pad, nrow * (s + pad) + pad))
    for i in range(N):
        r, c = divmod(i, nrow)
        grid[:, pad + r * (s + pad): pad + r * (s + pad) + s, pad + c * (s + pad): pad + c * (s + pad) + s] = x[i]
    return (grid.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
