"""Report on the embedded prior: does it draw each category, and how well does it denoise held-out shapes?

Writes under ``--out`` (default experiments/results/):

- ``prior_samples.png``: one row per category (last row: unconditional). Left of the gap: held-out
  renders (reference seeds, exact builds, random backgrounds), right: DDIM samples of the prior at
  the SDS guidance scale.
- ``prior_samples_guidance.png``: the same samples at guidance s = 0 / s_default / 2 s_default
  (official form eps_c + s (eps_c - eps_u)), one block each, to show what the guidance does.
- ``prior_report.json`` / ``.md``: held-out denoising loss per category with the true class, the null
  class and the wrong classes (averaged), the same for an untrained model of the same architecture,
  loss per timestep, model size, training summary, and the time of one SDS step.

    python experiments/prior_report.py [--model DIR] [--heldout DIR/data_heldout.npz] [--per-category 4]

Without ``--heldout`` the reference seeds are rendered here (exact builds, as the optimiser sees them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import apap_mi  # noqa: E402,F401
from apap_mi.prior.tiny import CONFIG_FILE, TinyPrior, build_unet, ddim_sample, default_weights_dir  # noqa: E402
from apap_mi.synth.benchmark import REFERENCE_SEEDS  # noqa: E402
from apap_mi.prior.train_tiny import (  # noqa: E402
    RenderSet,
    composite_batch,
    evaluate_loss,
    generate_renders,
    image_grid,
    synth_renderer,
)

TIMESTEPS = (50, 200, 400, 600, 800, 950)


def category_losses(unet, alphas_cumprod, data: RenderSet, null_class: int) -> dict:
    """Per category: epsilon MSE with the true label, the null label and each wrong label (mean)."""
    out = {}
    K = len(data.categories)
    for c, name in enumerate(data.categories):
        sub = data.subset(np.flatnonzero(data.labels == c))
        if len(sub) == 0:
            continue
        n = len(sub)
        true = evaluate_loss(unet, alphas_cumprod, sub, TIMESTEPS, n)
        null = evaluate_loss(unet, alphas_cumprod, sub, TIMESTEPS, n, label=null_class)
        wrong = [evaluate_loss(unet, alphas_cumprod, sub, TIMESTEPS, n, label=k) for k in range(K) if k != c]
        out[name] = {"images": n, "true_class": true, "null_class": null, "wrong_class_mean": float(np.mean(wrong)),
                     "wrong_class_min": float(np.min(wrong))}
    return out


def per_timestep(unet, alphas_cumprod, data: RenderSet, n: int) -> dict:
    return {int(t): evaluate_loss(unet, alphas_cumprod, data, (t,), n) for t in TIMESTEPS}


def sds_step_seconds(prior: TinyPrior, resolution: int, repeats: int = 10) -> float:
    """Median time of one SDS loss + backward to a (1, 3, resolution, resolution) image."""
    prior.set_category(prior.config.categories[0])
    g = torch.Generator().manual_seed(0)
    times = []
    for _ in range(repeats + 1):
        x = torch.rand(1, 3, resolution, resolution, requires_grad=True)
        t0 = time.perf_counter()
        prior.sds_loss(x, generator=g).backward()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def sds_statistics(prior: TinyPrior, data: RenderSet, scales=(0.0, 1.0, 3.0, 10.0, 30.0, 100.0), draws: int = 8) -> dict:
    """Per guidance scale s: mean |w(t)(eps_hat - eps)| before the clamp and the fraction of entries the
    +-clip clamp cuts, over held-out renders (true class) and random t, eps: how s should be set."""
    from apap_mi.prior.base import guided_noise, sample_timestep
    from apap_mi.prior.tiny import add_noise

    g = torch.Generator().manual_seed(5)
    images = torch.from_numpy(data.images)
    masks = torch.from_numpy(data.masks)
    out = {}
    for s in scales:
        mags, clipped = [], []
        g.manual_seed(5)
        for _ in range(draws):
            idx = torch.randint(0, len(data), (16,), generator=g)
            x0 = composite_batch(images[idx], masks[idx], g, flip=False)
            t = sample_timestep(prior.config.num_train_timesteps, prior.sds, g)
            eps = torch.randn(x0.shape, generator=g)
            ab = prior.alphas_cumprod[t]
            x_t = add_noise(x0, eps, ab.expand(16))
            labels = torch.from_numpy(data.labels[idx.numpy()])
            with torch.no_grad():
                tt = torch.full((32,), t)
                e = prior.unet(torch.cat([x_t, x_t]), tt,
                               class_labels=torch.cat([labels, torch.full_like(labels, prior.config.null_class)])).sample
            raw = (1 - ab) * (guided_noise(e[:16], e[16:], s) - eps)
            mags.append(raw.abs().mean().item())
            clipped.append((raw.abs() > prior.sds.grad_clip).float().mean().item())
        out[f"{s:g}"] = {"mean_abs_grad": float(np.mean(mags)), "clamped_fraction": float(np.mean(clipped))}
    return out


def draw_figures(prior: TinyPrior, data: RenderSet, out: Path, n_samples: int, real_per_row: int, steps: int) -> dict:
    from PIL import Image

    cfg = prior.config
    K = len(cfg.categories)
    g = torch.Generator().manual_seed(0)
    rows_real = []
    for c in range(K):
        idx = np.flatnonzero(data.labels == c)[:real_per_row]
        x = composite_batch(torch.from_numpy(data.images[idx]), torch.from_numpy(data.masks[idx]), g, flip=False)
        x = (x + 1) / 2
        if len(idx) < real_per_row:
            x = torch.cat([x, torch.ones(real_per_row - len(idx), 3, cfg.image_size, cfg.image_size)])
        rows_real.append(x)
    rows_real.append(torch.ones(real_per_row, 3, cfg.image_size, cfg.image_size))  # no real row for "unconditional"
    labels = [c for c in range(K + 1) for _ in range(n_samples)]
    s0 = prior.sds.guidance_scale
    times = {}
    grids = {}
    for s in (0.0, s0, 2 * s0):
        t0 = time.perf_counter()
        grids[s] = ddim_sample(prior.unet, cfg, labels, steps, s, torch.Generator().manual_seed(1))
        times[s] = time.perf_counter() - t0
    gap = torch.ones(1, 3, cfg.image_size, cfg.image_size)
    tiles = []
    for r in range(K + 1):
        tiles += list(rows_real[r]) + [gap[0]] + list(grids[s0][r * n_samples:(r + 1) * n_samples])
    ncol = real_per_row + 1 + n_samples
    _save_labelled(image_grid(torch.stack(tiles), nrow=ncol, scale=3, pad=2), list(cfg.categories) + ["(null)"],
                   out / "prior_samples.png",
                   f"left: held-out renders | right: DDIM {steps} steps, guidance s = {s0:g}")
    tiles = []
    for r in range(K + 1):
        for j, s in enumerate((0.0, s0, 2 * s0)):
            tiles += list(grids[s][r * n_samples:(r + 1) * n_samples][: n_samples // 2])
            if j < 2:
                tiles.append(gap[0])
    ncol = 3 * (n_samples // 2) + 2
    _save_labelled(image_grid(torch.stack(tiles), nrow=ncol, scale=3, pad=2), list(cfg.categories) + ["(null)"],
                   out / "prior_samples_guidance.png", f"guidance s = 0 | {s0:g} | {2 * s0:g}")
    return {f"{s:g}": times[s] for s in times}


def _save_labelled(grid: np.ndarray, row_names: list[str], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w, _ = grid.shape
    dpi = 100
    fig = plt.figure(figsize=((w + 110) / dpi, (h + 30) / dpi), dpi=dpi)
    ax = fig.add_axes([110 / (w + 110), 0, w / (w + 110), h / (h + 30)])
    ax.imshow(grid, interpolation="nearest")
    ax.set_xticks([])
    rows = len(row_names)
    ax.set_yticks([(i + 0.5) * h / rows for i in range(rows)], row_names, fontsize=9)
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=None, help="prior directory (default: the shipped weights)")
    p.add_argument("--heldout", type=Path, default=None, help="held-out RenderSet .npz (default: render here)")
    p.add_argument("--per-category", type=int, default=4, help="reference seeds rendered per category")
    p.add_argument("--samples", type=int, default=8, help="DDIM samples per category")
    p.add_argument("--steps", type=int, default=50, help="DDIM steps")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    prior = TinyPrior(args.model)
    cfg = prior.config
    if args.heldout is not None:
        data = RenderSet.load(args.heldout)
        source = (f"{args.heldout.name}: seeds {int(data.seeds.min())}..{int(data.seeds.max())}, "
                  f"{len(set(data.kinds.tolist()))} kinds ({', '.join(sorted(set(data.kinds.tolist())))})")
    else:
        seeds = range(REFERENCE_SEEDS.start, REFERENCE_SEEDS.start + args.per_category)
        data = generate_renders(cfg.categories, seeds, synth_renderer(2 * cfg.image_size, 8, exact=True), cfg.image_size)
        source = f"rendered here: reference seeds {seeds.start}..{seeds.stop - 1}, exact builds"
    if data.categories != cfg.categories:
        raise SystemExit(f"held-out categories {data.categories} differ from the prior's {cfg.categories}")
    if set(data.seeds.tolist()) & set(range(REFERENCE_SEEDS.start)):
        raise SystemExit("the held-out set contains training seeds")

    untrained = build_unet(cfg, seed=0).eval()
    ac = prior.alphas_cumprod
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                   f"{torch.get_num_threads()} torch thread(s)",
        "model": cfg.to_dict(),
        "parameters": sum(p.numel() for p in prior.unet.parameters()),
        "training": json.loads((Path(args.model or default_weights_dir()) / CONFIG_FILE).read_text())["training"],
        "heldout": {"source": source, "images": len(data), "timesteps": list(TIMESTEPS)},
        "loss_trained": {"all": evaluate_loss(prior.unet, ac, data, TIMESTEPS, len(data)),
                         "per_timestep": per_timestep(prior.unet, ac, data, len(data)),
                         "per_category": category_losses(prior.unet, ac, data, cfg.null_class)},
        "loss_untrained": {"all": evaluate_loss(untrained, ac, data, TIMESTEPS, len(data))},
        "sds_step_seconds": {f"{r}px": sds_step_seconds(prior, r) for r in (cfg.image_size, 2 * cfg.image_size)},
        "guidance_scale": prior.sds.guidance_scale,
        "sds_by_guidance": sds_statistics(prior, data),
    }
    report["sampling_seconds"] = draw_figures(prior, data, args.out, args.samples, 6, args.steps)
    (args.out / "prior_report.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "prior_report.md").write_text(markdown(report))
    print(markdown(report))
    return 0


def markdown(r: dict) -> str:
    tr = r["training"]
    lines = [
        "# Embedded prior report",
        "",
        f"Produced by `python experiments/prior_report.py` on {r['machine']}.",
        "",
        f"- Model: UNet2DModel, {r['parameters']:,} parameters, {r['model']['image_size']} px, widths "
        f"{r['model']['block_out_channels']}, {len(r['model']['categories'])} categories + null class.",
    ]
    if tr:
        fe = tr.get("final_eval") or {}
        lines.append(
            f"- Training: {tr['steps']} steps x batch {tr['batch_size']} in {tr['minutes']:.1f} min "
            f"({tr['seconds_per_step']:.2f} s/step), {tr['train_images']} training images; at the end: "
            f"train-subset loss {fe.get('train_eval', float('nan')):.4f}, held-out {fe.get('heldout_eval', float('nan')):.4f} "
            "(EMA weights, fixed t and noise)."
        )
    lines += [
        f"- Held-out set: {r['heldout']['images']} images ({r['heldout']['source']}); losses are epsilon MSE over "
        f"t in {r['heldout']['timesteps']}, fixed noise and backgrounds.",
        f"- Held-out loss: trained {r['loss_trained']['all']:.4f}, untrained model of the same architecture "
        f"{r['loss_untrained']['all']:.4f}.",
        f"- One SDS step (CFG, s = {r['guidance_scale']:g}, backward to the image): "
        + ", ".join(f"{k}: {v * 1000:.0f} ms" for k, v in r["sds_step_seconds"].items()) + ".",
        "",
        "| t | held-out loss |",
        "|---|---|",
    ]
    lines += [f"| {t} | {v:.4f} |" for t, v in r["loss_trained"]["per_timestep"].items()]
    lines += ["", "SDS gradient w(t)(eps_hat - eps) on held-out renders by guidance scale s (clamp +-2):", "",
              "| s | mean abs | clamped fraction |", "|---|---|---|"]
    lines += [f"| {k} | {v['mean_abs_grad']:.3f} | {v['clamped_fraction']:.4f} |" for k, v in r["sds_by_guidance"].items()]
    lines += ["", "| category | images | true class | null class | wrong classes (mean) | wrong (min) |", "|---|---|---|---|---|---|"]
    for name, v in r["loss_trained"]["per_category"].items():
        lines.append(f"| {name} | {v['images']} | {v['true_class']:.4f} | {v['null_class']:.4f} | "
                     f"{v['wrong_class_mean']:.4f} | {v['wrong_class_min']:.4f} |")
    lines += ["", "Samples: `prior_samples.png` (held-out renders left, samples right), `prior_samples_guidance.png`.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
