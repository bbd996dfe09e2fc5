"""Does the embedded prior's own image of an L_h result point towards the intended shape?

The ceiling (``results/validation_ceiling``: the SecondStage with renders of build(θ') in place of the
prior) shows that the SecondStage reaches the intended shapes when its prior's images are right. This
script measures, in image space and without running Alg. 1, how right the embedded prior's images are:
for each APAP-Synth edit it renders the L_h only result x_h and the intended shape x* from the SecondStage's
view at the prior's working size, noises x_h to t and denoises it in ``--ddim-steps`` deterministic guided
DDIM steps (SDEdit, Meng et al. 2022), over ``--backgrounds`` random background colours and ``--draws``
noises each, and averages the change m = mean(x̂ - x_h). With Δ = x* - x_h the way to the answer:

- **along** = <m, Δ> / |Δ|²: the fraction of the way to the answer the prior's image moves (1 at the ceiling;
  0: no move along it; below 0: away from it);
- **cos** = <m, Δ> / (|m| |Δ|): how much of the prior's change is that move (1 at the ceiling; the rest of
  the change is what the prior would add that the answer does not have);
- **back** = <m*, -Δ> / |Δ|², the control: the same for the prior's image of the answer x* itself, towards x_h.
  Denoising blurs, and a blurred image of either shape lies partly towards the other, so only a move along
  Δ larger than this (**net** = along - back > 0) says that the prior prefers the answer to the L_h result.

Class-conditional prior with guidance as the SecondStage's (``TinySDSConfig``), without the instance LoRA
(the family's judgement, as the gate's); ``--lora`` loads the adapter the batch's runs trained
(``lora_cache`` of the edit's folder) where there is one.

    python experiments/prior_images.py --split validation --edits-2d 24

It needs the edits' L_h only runs (it runs them where missing: a second each). Writes ``NAME.{md,json}``
(default ``prior_images``) and a figure; ``--from-json`` rewrites the table of a stored JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from experiments import common  # noqa: E402
from apap_mi.synth.benchmark import BENCHMARK_SEED_START, VALIDATION_SEED_START  # noqa: E402


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", choices=("validation", "benchmark"), default="validation")
    p.add_argument("--edits-2d", type=int, default=12)
    p.add_argument("--ts", type=float, nargs="+", default=[0.3, 0.5, 0.7],
                   help="noise levels t (fractions of the training steps) to denoise from (default 0.3 0.5 0.7)")
    p.add_argument("--ddim-steps", type=int, default=10, help="DDIM steps from t to 0 (default 10)")
    p.add_argument("--backgrounds", type=int, default=4, help="random background colours per edit (default 4)")
    p.add_argument("--draws", type=int, default=4, help="noises per background and t (default 4)")
    p.add_argument("--lora", action="store_true", help="load the instance LoRA of the batch's runs where there is one")
    p.add_argument("--model", type=Path, help="embedded prior weights (default: shipped)")
    p.add_argument("--rig", help="camera rig of the renders (default: the 2D preset's)")
    p.add_argument("--exemplars", type=Path, help="an exemplar prior's folder (apap_mi.prior.exemplar) in place of the "
                   "embedded DDPM")
    p.add_argument("--bandwidth", type=float, default=None, help="the exemplar prior's kernel width h (default: its own)")
    p.add_argument("--exemplar-size", type=int, default=None, help="the exemplar prior's working size (default: its own)")
    p.add_argument("--neighbours", type=int, default=None, help="the exemplar prior's k (default: its own)")
    p.add_argument("--name", default="prior_images")
    p.add_argument("--runs", type=Path, default=common.RUNS)
    p.add_argument("--out", type=Path, default=common.RESULTS)
    common.add_from_json_argument(p)
    args = p.parse_args(argv)
    if args.exemplars is not None and args.lora:
        p.error("--lora loads the embedded DDPM's adapters; the exemplar prior (--exemplars) has none")
    if min(args.ddim_steps, args.backgrounds, args.draws, args.edits_2d) < 1:
        p.error("--ddim-steps, --backgrounds, --draws and --edits-2d must be at least 1")
    if not all(0 < t < 1 for t in args.ts):
        p.error(f"--ts must lie in (0, 1), got {args.ts}")
    return args


def projection(change: np.ndarray, way: np.ndarray) -> tuple[float, float]:
    """(along, cos) of the mean change ``change`` against the way to the answer ``way`` (see the docstring)."""
    m, d = change.ravel().astype(np.float64), way.ravel().astype(np.float64)
    dd = float(d @ d)
    if dd == 0.0:
        return float("nan"), float("nan")
    mm = float(np.sqrt(m @ m))
    return float(m @ d) / dd, (float(m @ d) / (mm * np.sqrt(dd)) if mm > 0 else 0.0)


def denoised(prior, x0, t: int, steps: int, generator):
    """SDEdit of model-space images x0 (B, 3, S, S): noised to t with draws of ``generator``, then ``steps`` guided
    DDIM steps to x̂_0 (:meth:`TinyPrior.ddim_denoise`, the chain of ``--sds-denoise-steps``)."""
    import torch

    from apap_mi.prior.tiny import add_noise

    eps = torch.randn(x0.shape, generator=generator)
    tt = torch.full((len(x0),), t, dtype=torch.long)
    with torch.no_grad():
        return prior.ddim_denoise(add_noise(x0, eps, prior.alphas_cumprod[tt]), tt, steps)


def exemplar_prior(args, category):
    """The exemplar prior of ``--exemplars`` with ``--bandwidth`` and ``--exemplar-size`` where given."""
    from apap_mi.prior.exemplar import ExemplarPrior, read_exemplar_config

    config = read_exemplar_config(args.exemplars)
    changes = {k: v for k, v in (("bandwidth", args.bandwidth), ("image_size", args.exemplar_size),
                                                     ("neighbours", args.neighbours)) if v is not None}
    return ExemplarPrior.load(args.exemplars, object_name=category, config=dataclasses.replace(config, **changes))


def run(args):
    import torch

    from apap_mi.prior.tiny import TinyPrior, to_model_space
    from apap_mi.render import Renderer

    settings = common.RunSettings(model=str(args.model) if args.model else None, device="cpu")
    first = VALIDATION_SEED_START if args.split == "validation" else BENCHMARK_SEED_START
    tasks = common.synth_tasks("2d", args.edits_2d, first_seed=first)
    root = args.runs / settings.tag()
    common.run_batch(tasks, ["lh_only"], settings, root)
    rows, panels = [], []
    for task in tasks:
        folder = root / task.id
        inst = common.load_instance(folder)
        V_h = np.load(common.method_dir(root, task.id, "lh_only") / "result.npz")["V"]
        prior = (TinyPrior(args.model, object_name=inst.category) if args.exemplars is None
                 else exemplar_prior(args, inst.category))
        lora = folder / "lora_cache"
        adapted = bool(args.lora and lora.is_dir())
        if adapted:
            prior.load_adapter(lora, object_name=inst.category)
        config = settings.deform_config(common.METHODS["ours"], inst.object_name).resolved(inst.source, inst.edit, prior)
        if args.rig:
            config = dataclasses.replace(config, rig=args.rig)
        size = prior.image_size
        g = torch.Generator().manual_seed(0)
        colours = torch.rand(args.backgrounds, 3, generator=g)

        def renders(mesh, V):
            r = Renderer(mesh, views=config.rig, resolution=config.resolution, spp=config.spp, look=config.look,
                         variant=config.variant)
            Vt = torch.as_tensor(V, dtype=torch.float32)
            with torch.no_grad():
                imgs = [r(Vt, view=0, seed=0, background=c, need_mask=False)[0].permute(2, 0, 1) for c in colours]
            return to_model_space(torch.stack(imgs), size)

        x_h, x_star = renders(inst.source, V_h), renders(inst.target, inst.target.V)
        way = (x_star - x_h).numpy()
        row = {"task": task.id, "category": inst.category, "adapted": adapted,
               "distance_lh": float(np.sqrt((way ** 2).mean()))}
        shown = [x_h[0]]
        T = prior.config.num_train_timesteps
        for t_frac in args.ts:
            t = int(round(t_frac * T))
            x0 = x_h.repeat(args.draws, 1, 1, 1)
            x_hat = denoised(prior, x0, t, args.ddim_steps, g)
            change = (x_hat - x0).view(args.draws, *x_h.shape).mean(dim=0).numpy()
            along, cos = projection(change, way)
            x0_star = x_star.repeat(args.draws, 1, 1, 1)
            change_star = (denoised(prior, x0_star, t, args.ddim_steps, g) - x0_star).view(
                args.draws, *x_star.shape).mean(dim=0).numpy()
            back, _ = projection(change_star, -way)
            row[f"along_{t_frac:g}"], row[f"cos_{t_frac:g}"], row[f"back_{t_frac:g}"] = along, cos, back
            shown.append(x_hat[0])
        shown.append(x_star[0])
        rows.append(row)
        panels.append(torch.stack(shown))
    data = {"machine": common.machine(), "settings": settings.describe(), "split": args.split, "ts": args.ts,
            "ddim_steps": args.ddim_steps, "backgrounds": args.backgrounds, "draws": args.draws,
            "lora": args.lora, "rig": args.rig,
            "exemplars": None if args.exemplars is None else dataclasses.asdict(prior.exemplar), "rows": rows}
    stem = common.output_stem(args.out, args.name, False)
    figure = figure_of(panels, [r["task"] for r in rows], args.ts, stem.parent / (stem.name + ".png"))
    return data, stem, figure


def figure_of(panels, names, ts, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = ["L_h only"] + [f"prior's image, t = {t:g}" for t in ts] + ["intended build(θ')"]
    fig, axes = plt.subplots(len(panels), len(cols), figsize=(1.6 * len(cols), 1.6 * len(panels)), squeeze=False)
    for i, (row, name) in enumerate(zip(panels, names)):
        for j, img in enumerate(row):
            ax = axes[i, j]
            ax.imshow(((img.clamp(-1, 1) + 1) / 2).permute(1, 2, 0).numpy())
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=7)
            if j == 0:
                ax.set_ylabel(name.replace("2d_", "").replace("_", " ", 1), fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def table(data: dict, figure: Path | None) -> list[tuple[str, str]]:
    ts = data["ts"]
    head = "| edit | RMS to the answer (L_h) | " + " | ".join(f"along / back / cos, t={t:g}" for t in ts) + " |"
    lines = [head, "|" + "---|" * (2 + len(ts))]
    for r in data["rows"]:
        lines.append(f"| {r['task']} | {r['distance_lh']:.3f} | " + " | ".join(
            f"{r[f'along_{t:g}']:+.2f} / {r[f'back_{t:g}']:+.2f} / {r[f'cos_{t:g}']:+.2f}" for t in ts) + " |")
    summary = ["| t | along > 0 | net = along − back > 0 | median along | median back | median net | median cos |",
               "|---|---|---|---|---|---|---|"]
    for t in ts:
        a = np.array([r[f"along_{t:g}"] for r in data["rows"]])
        b = np.array([r[f"back_{t:g}"] for r in data["rows"]])
        c = np.array([r[f"cos_{t:g}"] for r in data["rows"]])
        n = len(a)
        summary.append(f"| {t:g} | {int((a > 0).sum())} of {n} | {int((a - b > 0).sum())} of {n} | {np.median(a):+.2f} | "
                       f"{np.median(b):+.2f} | {np.median(a - b):+.2f} | {np.median(c):+.2f} |")
    m = data["machine"]
    notes = (f"- {len(data['rows'])} APAP-Synth {data['split']} 2D edits; SDEdit from the L_h only result with "
             f"{data['ddim_steps']} guided DDIM steps, {data['backgrounds']} background colours x {data['draws']} noises "
             f"per t; "
             + (f"prior `tiny` (weights {data['settings'].get('weights')}), " if not data.get("exemplars") else
                "the exemplar prior (" + ", ".join(f"{k} {v}" for k, v in data["exemplars"].items()) + "), ")
             + ("instance LoRA of the runs where present" if data["lora"] else "no instance LoRA")
             + (f"; rig `{data['rig']}`" if data.get("rig") else "") + ".\n"
             f"- along: fraction of the way from the L_h render to the intended render that the prior's mean change "
             f"covers (the ceiling: 1); back: the same for the prior's image of the answer, towards the L_h render "
             f"(the control: what denoising alone moves); cos: the share of the change along the way (the ceiling: 1).\n"
             f"- Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']}.")
    sections = [("Summary", "\n".join(summary)), ("Per edit", "\n".join(lines)), ("Notes", notes)]
    if figure is not None:
        sections.append(("Figure", f"![the prior's images]({figure.name})"))
    return sections


def main(argv=None) -> int:
    args = parse(argv)
    data, stem, figure = common.stored_or_run(args, run)
    written = common.write_report(stem, "The embedded prior's images of L_h results against the answer",
                                  table(data, figure), data)
    common.print_written(written, figure, args.from_json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
