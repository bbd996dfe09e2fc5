"""Would more training pay? Validation plausibility of the embedded prior against its training compute.

Each point is one set of prior weights: the EMA weights that ``apap-mi train-prior --keep-every K``
kept at steps K, 2K, ... of one training run (``TRAIN_DIR/steps/STEP/``), and, for reference, the
shipped weights. For each, ``synth_plausibility.py`` runs an APAP method (``--method``; by default ``ours``,
the embedded prior's preset) and L_h only on the same APAP-Synth **validation** edits (seeds 30000 on, never the
benchmark's), and this script gathers the mean distance to the family and Chamfer distance to the
intended shape build(θ'), the edits on which APAP beats L_h only, and the held-out denoising loss
of the training log at that step.

    apap-mi train-prior --out experiments/runs/prior_scaling --steps 7000 --checkpoint-every 500 \\
        --keep-every 1000 --train-per-category 64 --heldout-per-category 6
    python experiments/prior_scaling.py --train-dir experiments/runs/prior_scaling --edits-2d 4

The SecondStage itself, without the gate, on the 64 px candidate's kept steps (``results/prior64_scaling``):

    python experiments/prior_scaling.py --train-dir experiments/runs/prior64 --steps 1000 2000 3000 3500 \\
        --method ours_dds_1draw_nogate --name prior64_scaling --edits-2d 12 --jobs 2

A wider 64 px model (UNet widths 16,32,96,192, 5.8 M parameters) on the same renders and schedule, at its step 2000
(``results/prior64w_scaling``):

    apap-mi train-prior --out experiments/runs/prior64w --steps 3500 --checkpoint-every 500 --keep-every 500 \\
        --train-per-category 64 --heldout-per-category 6 --image-size 64 --channels 16,32,96,192 --threads 2 \\
        --data experiments/runs/prior64/data_train.npz --heldout-data experiments/runs/prior64/data_heldout.npz
    python experiments/prior_scaling.py --train-dir experiments/runs/prior64w --steps 2000 --no-shipped \\
        --method ours_dds_1draw_nogate --name prior64w_scaling --edits-2d 12 --jobs 2

Writes ``NAME.{md,json,png}`` (``--name``, default ``prior_scaling``) into ``--out``; the runs go to ``--runs``
as the other scripts'. ``--from-json`` rewrites the table of a stored JSON without running anything.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

METRICS = (("family_distance", "dist. to family ↓"), ("chamfer_to_intended", "Chamfer to intended ↓"))


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-dir", type=Path, help="an `apap-mi train-prior --keep-every` folder (needed unless --from-json)")
    p.add_argument("--steps", type=int, nargs="+", help="the kept steps to evaluate (default: all kept)")
    p.add_argument("--no-shipped", action="store_true", help="leave out the shipped weights")
    p.add_argument("--edits-2d", type=int, default=4, help="validation 2D edits (default 4)")
    p.add_argument("--edits-3d", type=int, default=0, help="validation 3D edits (default 0)")
    p.add_argument("--method", default="ours", choices=sorted(common.METHODS),
                   help="the APAP method run beside L_h only (default `ours`: `apap-mi deform` with no flags; "
                        "`ours_dds_1draw_nogate` shows the SecondStage itself, without the gate)")
    p.add_argument("--name", default="prior_scaling", help="stem of the written table and figure")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--runs", type=Path, default=common.REPO / "experiments" / "runs")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    common.add_from_json_argument(p)
    return p.parse_args(argv)


def models(args) -> list[dict]:
    """The weights to evaluate: kept steps of the run (with their log record), then the shipped ones."""
    log = args.train_dir / "log.jsonl"
    records = {r["step"]: r for r in (json.loads(x) for x in log.read_text().splitlines() if x.strip())} if log.is_file() else {}
    kept = sorted(int(p.name) for p in (args.train_dir / "steps").glob("[0-9]*") if (p / "unet.safetensors").is_file())
    if args.steps:
        missing = sorted(set(args.steps) - set(kept))
        if missing:
            raise SystemExit(f"error: steps {missing} were not kept in {args.train_dir / 'steps'} (kept: {kept})")
        kept = sorted(args.steps)
    config = json.loads((args.train_dir / "steps" / f"{kept[0]:06d}" / "config.json").read_text()) if kept else {}
    out = [{"label": f"step {s}", "dir": str(args.train_dir / "steps" / f"{s:06d}"), "step": s,
            "heldout_eval": records.get(s, {}).get("heldout_eval"), "minutes": records.get(s, {}).get("minutes"),
            "run": "this run"} for s in kept]
    if not args.no_shipped:
        from apap_mi.prior.tiny import default_weights_dir

        shipped = json.loads((Path(default_weights_dir()) / "config.json").read_text())["training"]
        out.append({"label": "shipped", "dir": None, "step": shipped["steps"],
                    "heldout_eval": shipped["final_eval"]["heldout_eval"], "minutes": shipped["minutes"],
                    "run": "shipped (its own schedule)"})
    if config and config.get("training", {}).get("data") is None:
        print("[prior_scaling] note: the kept weights record no data settings", flush=True)
    return out


def evaluate(args, model: dict) -> dict:
    """synth_plausibility on the validation edits with these weights: per-edit rows of ours and L_h only."""
    from experiments import synth_plausibility

    name = f"{args.name}_" + model["label"].replace(" ", "_")
    argv = ["--split", "validation", "--edits-2d", str(args.edits_2d), "--edits-3d", str(args.edits_3d),
            "--methods", args.method, "lh_only", "--name", name, "--out", str(args.runs / "prior_scaling_tables"),
            "--runs", str(args.runs), "--jobs", str(args.jobs)]
    if model["dir"]:
        argv += ["--model", model["dir"]]
    synth_plausibility.main(argv)
    data = json.loads((args.runs / "prior_scaling_tables" / f"{name}.json").read_text())
    rows = [r for dim in data["dims"].values() for r in dim["rows"]
            if r["key"] in (args.method, "lh_only") and r.get("status") == "ok"]
    return {**model, "rows": rows, "weights": data["settings"].get("weights")}


def summary(entry: dict, method: str = "ours") -> dict:
    """Means of ``method`` and L_h only over the edits both ran, and the edits on which ``method`` is lower."""
    import numpy as np

    by = {(r["task"], r["key"]): r for r in entry["rows"]}
    tasks = sorted({t for t, _ in by if (t, method) in by and (t, "lh_only") in by})
    row = {"label": entry["label"], "step": entry["step"], "heldout_eval": entry["heldout_eval"], "n": len(tasks)}
    for key, _ in METRICS:
        ours = [by[(t, method)][key] for t in tasks]
        lh = [by[(t, "lh_only")][key] for t in tasks]
        row[f"{key}_ours"] = float(np.mean(ours)) if ours else None
        row[f"{key}_lh"] = float(np.mean(lh)) if lh else None
        row[f"{key}_wins"] = f"{sum(o < h - 1e-6 for o, h in zip(ours, lh))}/{len(ours)}"
    return row


COLUMNS = [Column("label", "weights", "{}"), Column("step", "training steps", "{}"),
           Column("heldout_eval", "held-out loss", "{:.4f}"), Column("n", "edits", "{}")] + [
    c for key, head in METRICS for c in (Column(f"{key}_ours", f"{head} APAP", "{:.4f}"),
                                         Column(f"{key}_lh", f"{head} L_h only", "{:.4f}"),
                                         Column(f"{key}_wins", "APAP better", "{}"))]


def figure(rows: list[dict], path: Path, method_label: str = "Ours") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = [r for r in rows if r["label"] != "shipped"]
    shipped = [r for r in rows if r["label"] == "shipped"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), dpi=110)
    for ax, (key, head) in zip(axes, METRICS):
        ax.plot([r["step"] for r in run], [r[f"{key}_ours"] for r in run], "o-", label="APAP (this run)")
        for r in shipped:
            ax.plot([r["step"]], [r[f"{key}_ours"]], "s", color="tab:green", label="APAP (shipped weights)")
        lh = [r[f"{key}_lh"] for r in rows if r[f"{key}_lh"] is not None]
        if lh:
            ax.axhline(lh[0], color="tab:red", ls="--", label="L_h only")
        ax.set_xlabel("training steps (batch 32)")
        ax.set_title(head)
        ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot([r["step"] for r in run], [r["heldout_eval"] for r in run], "o-")
    for r in shipped:
        ax.plot([r["step"]], [r["heldout_eval"]], "s", color="tab:green")
    ax.set_xlabel("training steps (batch 32)")
    ax.set_title("held-out denoising loss ↓")
    fig.suptitle(f"APAP: {method_label}, on validation edits, against the training steps of its prior", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args) -> tuple[dict, Path, Path]:
    """Evaluate every set of weights; (data, stem, figure)."""
    if args.train_dir is None:
        raise SystemExit("error: --train-dir is needed (or --from-json)")
    entries = [evaluate(args, m) for m in models(args)]
    rows = [summary(e, args.method) for e in entries]
    stem = args.out / args.name
    args.out.mkdir(parents=True, exist_ok=True)
    figure(rows, stem.with_suffix(".png"), common.METHODS[args.method].label)
    data = {"rows": rows, "entries": entries, "train_dir": str(args.train_dir), "method": args.method,
            "edits_2d": args.edits_2d, "edits_3d": args.edits_3d, "machine": common.machine()}
    return data, stem, stem.with_suffix(".png")


def sections(data: dict, figure_name: str) -> list[tuple[str, str]]:
    """The report's table and notes, from the stored data alone (so ``--from-json`` writes the same)."""
    # a JSON of the first curves (before --method) ran `ours` on every row's edits
    method, n, m = data.get("method", "ours"), data["rows"][0]["n"] if data["rows"] else 0, data["machine"]
    notes = "\n".join([
        f"- Training run: `{data['train_dir']}` (its command in the module docstring); each 'step N' row is the EMA "
        "weights kept at that step of one run whose cosine learning-rate schedule spans all its steps, so the "
        "early rows are not converged models of that size of compute; 'shipped' is the packaged weights "
        "(3500 steps on its own schedule).",
        f"- Edits: {data.get('edits_2d', n)} 2D + {data.get('edits_3d', 0)} 3D APAP-Synth validation edits; APAP is "
        + ("`apap-mi deform` with no flags (the embedded preset)" if method == "ours"
           else f"the method `{method}` ({common.METHODS[method].label})")
        + " but for the weights; L_h only is `--stages first`.",
        "- 'APAP better': edits on which APAP's value is lower than L_h only's by more than 1e-6.",
        f"- Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']}.",
    ])
    return [("", common.markdown_table(data["rows"], COLUMNS) + f"\n\n![scaling]({figure_name})"), ("Notes", notes)]


def main(argv=None) -> int:
    args = parse(argv)
    data, stem, figure_path = common.stored_or_run(args, run)
    parts = sections(data, stem.name + ".png")
    written = common.write_report(stem, "Embedded prior: validation plausibility against training compute", parts, data)
    print(parts[0][1])
    common.print_written(written, figure_path, args.from_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
