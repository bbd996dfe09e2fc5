"""`apap-mi train-prior`: train the embedded DDPM prior on APAP-Synth renders.

Writes to ``--out DIR``: ``data_train.npz`` / ``data_heldout.npz`` (cached renders, reused by later
runs), ``checkpoint.pt`` (every ``--checkpoint-every`` steps; ``--resume`` continues it exactly),
``log.jsonl`` and ``loss.png`` (loss curve), ``samples.png`` (DDIM samples per category, one row per
category, last row unconditional) and, at the end, ``final/`` (EMA weights + config.json), the layout
``TinyPrior(DIR/final)`` loads and ``apap_mi/data/tiny_prior/`` ships.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from apap_mi.errors import UserError


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def add_parser(sub) -> None:
    from apap_mi.prior.tiny_config import TinyPriorConfig, TrainConfig

    m, t = TinyPriorConfig(), TrainConfig()
    p = sub.add_parser("train-prior", help="train the embedded DDPM prior on APAP-Synth renders", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output folder (data cache, checkpoints, final/)")
    p.add_argument("--resume", action="store_true", help="continue DIR/checkpoint.pt (same flags required)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--time-limit", type=float, default=None, metavar="MIN",
                   help="pause after MIN minutes at a checkpoint that --resume continues (e.g. a bounded GPU session)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the small model's "
                   "kernels gain nothing from more)")

    g = p.add_argument_group("training")
    g.add_argument("--steps", type=int, default=t.steps, help=f"optimiser steps (default {t.steps})")
    g.add_argument("--batch-size", type=int, default=t.batch_size, help=f"images per step (default {t.batch_size})")
    g.add_argument("--lr", type=float, default=t.lr, help=f"peak AdamW learning rate (default {t.lr})")
    g.add_argument("--ema-decay", type=float, default=t.ema_decay, help=f"EMA decay, 0 = off (default {t.ema_decay})")
    g.add_argument("--class-dropout", type=float, default=t.class_dropout,
                   help=f"probability of the null class per label, for CFG (default {t.class_dropout})")
    g.add_argument("--checkpoint-every", type=int, default=t.checkpoint_every,
                   help=f"steps between checkpoints, evaluations and pictures (default {t.checkpoint_every})")
    g.add_argument("--seed", type=int, default=t.seed, help="seed of initialisation and batches")
    g.add_argument("--keep-every", type=int, default=0, metavar="K",
                   help="also keep the EMA weights of every K-th step as DIR/steps/STEP/ (the layout --model "
                   "loads; for training-compute curves); K must be a multiple of --checkpoint-every (default 0: off)")

    g = p.add_argument_group("model")
    g.add_argument("--image-size", type=int, default=m.image_size, help=f"working resolution (default {m.image_size})")
    g.add_argument("--channels", type=_ints, default=m.block_out_channels,
                   help=f"UNet widths per level (default {','.join(map(str, m.block_out_channels))})")
    g.add_argument("--layers-per-block", type=int, default=m.layers_per_block, help="ResNet blocks per level")
    g.add_argument("--attention-levels", type=int, default=m.attention_levels, help="lowest levels with attention")
    g.add_argument("--norm-groups", type=int, default=m.norm_num_groups, help="GroupNorm groups")
    g.add_argument("--head-dim", type=int, default=m.attention_head_dim, help="channels per attention head")

    g = p.add_argument_group("data (rendered once, cached in DIR)")
    g.add_argument("--categories", type=_names, default=None, help="comma-separated families (default: all)")
    g.add_argument("--train-per-category", type=int, default=120, help="training samples per family (default 120)")
    g.add_argument("--heldout-per-category", type=int, default=8, help="held-out samples per family (default 8)")
    g.add_argument("--kinds", type=_names, default=("2d", "3d"), help="2d (side view), 3d (four views), or both")
    g.add_argument("--render-resolution", type=int, default=None, help="render size before the antialiased "
                   "downsampling (default 2 x image size, as the optimiser's preset)")
    g.add_argument("--spp", type=int, default=8, help="samples per pixel of the data renders (default 8)")
    g.add_argument("--data", type=Path, default=None, help="use this RenderSet .npz instead of rendering")
    g.add_argument("--heldout-data", type=Path, default=None, help="held-out RenderSet .npz (with --data)")
    p.set_defaults(func=run)


def _load_or_render(args, image_size: int):
    """(train, heldout, how they were made): given files, the DIR cache, or fresh renders of the families."""
    from apap_mi.prior.train_tiny import RenderSet, generate_renders, synth_renderer
    from apap_mi.synth.benchmark import REFERENCE_SEEDS, TRAIN_SEEDS

    if args.data is not None:
        train = RenderSet.load(args.data)
        heldout = RenderSet.load(args.heldout_data) if args.heldout_data is not None else None
        if args.categories is not None and tuple(args.categories) != train.categories:
            raise UserError(f"--categories {args.categories} differ from {args.data}'s {train.categories}")
        return train, heldout, {"train_file": str(args.data), "heldout_file": str(args.heldout_data)}
    if args.heldout_data is not None:
        raise UserError("--heldout-data needs --data")
    from apap_mi import synth

    categories = tuple(args.categories) if args.categories else tuple(synth.CATEGORIES)
    unknown = [c for c in categories if c not in synth.CATEGORIES]
    if unknown:
        raise UserError(f"unknown categories {unknown}; known: {list(synth.CATEGORIES)}")
    if args.train_per_category > len(TRAIN_SEEDS) or args.heldout_per_category > len(REFERENCE_SEEDS):
        raise UserError(f"at most {len(TRAIN_SEEDS)} training and {len(REFERENCE_SEEDS)} held-out samples per family")
    resolution = args.render_resolution or 2 * image_size
    settings = {"categories": list(categories), "kinds": list(args.kinds), "image_size": image_size,
                "render_resolution": resolution, "spp": args.spp, "train_meshes": "parts_mesh", "heldout_meshes": "build",
                "train_seeds": [TRAIN_SEEDS.start, TRAIN_SEEDS.start + args.train_per_category],
                "heldout_seeds": [REFERENCE_SEEDS.start, REFERENCE_SEEDS.start + args.heldout_per_category]}
    meta = args.out / "data.json"
    if meta.is_file() and json.loads(meta.read_text()) != settings:
        raise UserError(f"{args.out} holds renders made with other data settings ({meta}); use a new --out")
    sets = []
    # Training renders use the parts meshes (fast, same solid); held-out renders the exact builds the
    # optimiser deforms, so the held-out loss also measures that small tessellation gap.
    for name, start_stop, exact in (("train", settings["train_seeds"], False), ("heldout", settings["heldout_seeds"], True)):
        render = synth_renderer(resolution, args.spp, tuple(args.kinds), exact=exact)
        path = args.out / f"data_{name}.npz"
        if path.is_file():
            sets.append(RenderSet.load(path))
            continue
        print(f"[apap-mi] rendering {name} data: {len(categories)} families x {start_stop[1] - start_stop[0]} seeds")
        data = generate_renders(categories, range(*start_stop), render, image_size, progress=not args.no_progress)
        args.out.mkdir(parents=True, exist_ok=True)
        data.save(path)
        meta.write_text(json.dumps(settings, indent=2) + "\n")
        sets.append(data)
    return sets[0], sets[1], settings


def keep_weights(out: Path, step: int, model_cfg, ema, data_info: dict) -> Path:
    """The EMA weights of ``step`` as ``out/steps/STEP/`` (what ``TinyPrior(directory)`` and ``--model`` load)."""
    import json

    from apap_mi.prior.tiny import save_tiny

    log = out / "log.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.is_file() else []
    record = next((r for r in reversed(records) if r.get("step") == step), {})
    directory = out / "steps" / f"{step:06d}"
    save_tiny(directory, model_cfg, ema, extra={**record, "data": data_info})
    return directory


def run(args: argparse.Namespace) -> int:
    import torch
    from PIL import Image

    from apap_mi.prior.tiny import TinyPriorConfig, TinySDSConfig, ddim_sample
    from apap_mi.prior.train_tiny import TrainConfig, image_grid, train

    if args.threads < 1:
        raise UserError("--threads must be >= 1")
    if args.time_limit is not None and not args.time_limit > 0:
        raise UserError(f"--time-limit must be a number of minutes > 0, got {args.time_limit}")
    if args.keep_every < 0 or (args.keep_every and args.keep_every % args.checkpoint_every):
        raise UserError(f"--keep-every {args.keep_every} must be 0 or a multiple of --checkpoint-every "
                        f"{args.checkpoint_every} (weights are kept at checkpoints)")
    torch.set_num_threads(args.threads)
    train_set, heldout, data_info = _load_or_render(args, args.image_size)
    model_cfg = TinyPriorConfig(
        categories=train_set.categories, image_size=args.image_size, block_out_channels=args.channels,
        layers_per_block=args.layers_per_block, attention_levels=args.attention_levels,
        norm_num_groups=args.norm_groups, attention_head_dim=args.head_dim,
    )
    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, ema_decay=args.ema_decay,
                      class_dropout=args.class_dropout, checkpoint_every=args.checkpoint_every, seed=args.seed)
    per_class = 4

    def draw_samples(step: int, ema) -> None:
        labels = [c for c in range(model_cfg.null_class + 1) for _ in range(per_class)]
        x = ddim_sample(ema, model_cfg, labels, steps=20, guidance_scale=TinySDSConfig().guidance_scale, generator=torch.Generator().manual_seed(0))
        Image.fromarray(image_grid(x, nrow=per_class, scale=2)).save(args.out / "samples.png")
        if args.keep_every and step % args.keep_every == 0:
            keep_weights(args.out, step, model_cfg, ema, data_info)

    print(f"[apap-mi] {len(train_set)} training images, {0 if heldout is None else len(heldout)} held out, "
          f"{len(model_cfg.categories)} categories at {model_cfg.image_size}px")
    state = train(args.out, train_set, heldout, model_cfg, cfg, resume=args.resume, device=args.device,
                  progress=not args.no_progress, on_checkpoint=draw_samples, data_info=data_info,
                  time_limit=None if args.time_limit is None else 60.0 * args.time_limit)
    last = state.evals[-1] if state.evals else {}
    print(f"[apap-mi] step {state.step}/{cfg.steps} in {state.seconds / 60:.1f} min; "
          f"train-subset loss {last.get('train_eval', float('nan')):.4f}, held-out {last.get('heldout_eval', float('nan')):.4f}; "
          f"wrote {args.out}" + (f" (weights: {args.out / 'final'})" if state.step == cfg.steps else ""))
    return 0
