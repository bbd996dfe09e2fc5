"""Where should the 2D gate's threshold lie? What the SecondStage did, against the prior's gap (validation edits)

The gate (``DeformConfig.min_prior_gap``, :func:`apap_mi.trust.prior_gate`) runs the SecondStage only where the
prior finds the L_h result at least ``min_gap`` (relative) less plausible than the source; its 0.1 was set on 8
validation edits under SDS (``results/gate_validation.md``). This script reads one finished
``synth_plausibility.py`` batch that ran, on the same edits:

- the gated method (``--gated``, e.g. the default): its ``report.json`` holds the gap (``safeguards.gate``);
- the same settings without the gate (``--ungated``): what the SecondStage does on every edit;
- L_h only (``--baseline``),

and scores every threshold tau of ``--thresholds`` exactly: with tau the result is the ungated one where
gap >= tau and the L_h one elsewhere (:func:`gated_choice`). That is what a run with ``--min-prior-gap tau``
gives, since nothing else in the run depends on the gate; the table's "check" line measures it on the
gated runs themselves (the largest vertex difference between a gated run that ran the SecondStage and the
ungated run of the same edit).

    python experiments/synth_plausibility.py --split validation --edits-2d 24 --edits-3d 0 --n-reference 60 \\
        --name validation_gate24 --methods ours_dds_1draw ours_dds_1draw_nogate lh_only
    python experiments/gate_threshold.py --batch experiments/results/validation_gate24.json

For other weights, whose batch has no gated runs, ``--gaps-from-prior`` computes each edit's gap with the
batch's weights instead (the gate's own error on the L_h only result and the source)::

    python experiments/gate_threshold.py --batch experiments/results/validation_prior64.json --gaps-from-prior \\
        --name gate_threshold_prior64

Writes ``gate_threshold.{md,json,png}`` into ``--out`` (``--name``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402

METRICS = {"chamfer_to_intended": "Chamfer", "family_distance": "family"}
"""The two measures of the issue's bar (lower is better), by the name of the batch's rows."""
MEANS = {"chamfer_to_intended": "Chamfer ↓", "family_distance": "dist. to family ↓",
         "iou_distance_to_intended": "1−IoU ↓", "giqa": "k-NN GIQA ↑"}
THRESHOLDS = (-1.0, 0.0, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2)
"""Thresholds tried (-1: no gate: every gap is above it)."""


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=Path, nargs="+",
                   help="synth_plausibility results JSONs (e.g. one per seed) of the ungated method and the baseline")
    p.add_argument("--gap-runs", type=Path,
                   help="the runs folder whose gated runs give the gaps (default: each batch's own); the gap does not "
                   "depend on the run's seed (the gate's noise is seeded alike for every run and L_h only is deterministic)")
    p.add_argument("--gaps-from-prior", action="store_true",
                   help="compute each edit's gap with the batch's prior weights (the gate's own error on the L_h only "
                   "result and the source: gate_signals.edit_gap) where the batch has no gated runs, e.g. for new "
                   "weights; the check against gated runs is then not made")
    p.add_argument("--prior", choices=("tiny", "exemplar"), default="tiny",
                   help="the embedded prior whose gaps --gaps-from-prior computes (default: the DDPM)")
    p.add_argument("--gated", default="ours_dds_1draw", help="the method with the gate (gives the gaps)")
    p.add_argument("--ungated", default="ours_dds_1draw_nogate", help="the same settings without it")
    p.add_argument("--baseline", default="lh_only")
    p.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    p.add_argument("--current", type=float, default=0.1, help="the preset's threshold now (marked in the table)")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    p.add_argument("--name", default="gate_threshold")
    common.add_from_json_argument(p)
    return p.parse_args(argv)


def gated_choice(edits: list[dict], tau: float) -> list[dict]:
    """Per edit, the metrics a gate at ``tau`` gives: the ungated SecondStage's where gap >= tau, else L_h only's.

    ``edits``: dicts with "gap", "ungated" and "baseline" (metric dicts). Returns dicts with "runs" (bool) and
    "metrics"."""
    return [{"task": e["task"], "runs": e["gap"] >= tau, "metrics": e["ungated"] if e["gap"] >= tau else e["baseline"]}
            for e in edits]


def score(edits: list[dict], tau: float) -> dict:
    """Win counts against L_h only by each of :data:`METRICS`, the means of :data:`MEANS`, and the edits the
    SecondStage runs on, for a gate at ``tau``."""
    chosen = gated_choice(edits, tau)
    out = {"tau": tau, "runs": sum(c["runs"] for c in chosen)}
    for m in METRICS:
        signs = [common.outcome(c["metrics"][m], e["baseline"][m], False, common.TIE) for c, e in zip(chosen, edits)]
        out[m] = {"better": signs.count(1), "tie": signs.count(0), "worse": signs.count(-1)}
    out["net"] = sum(out[m]["better"] - out[m]["worse"] for m in METRICS)
    for m in MEANS:
        vals = [c["metrics"][m] for c in chosen if c["metrics"].get(m) is not None]
        out["mean_" + m] = sum(vals) / len(vals) if vals else None
    return out


def choose(scores: list[dict], current: float) -> dict:
    """The rule, fixed before the runs: most wins minus losses against L_h only by Chamfer and family distance
    together; among equals the current threshold if it is one of them, else the highest (fewest SecondStages)."""
    best = max(s["net"] for s in scores)
    tied = [s for s in scores if s["net"] == best]
    return next((s for s in tied if math.isclose(s["tau"], current)), max(tied, key=lambda s: s["tau"]))


def batch_edits(batch: dict, gated: str, ungated: str, baseline: str,
                gap_runs: Path | None = None, gap_of=None) -> tuple[list[dict], float | None]:
    """Per edit of ``batch`` with the ungated method and the baseline finished and a gated run in ``gap_runs``
    (default: the batch's runs): its gap and the ungated and L_h only metrics; and the largest vertex difference
    between a gated run that ran the SecondStage and the ungated run (where both are in the batch's runs).

    ``gap_of(folder)``, where given, computes an edit's gap from its run folder instead (no gated run is then
    read, and the difference is None)."""
    runs = Path(batch["runs"])
    gap_runs = runs if gap_runs is None else Path(gap_runs)
    rows = {(r["task"], r["key"]): r for r in batch["dims"]["2d"]["rows"] if r.get("status") == "ok"}
    edits, check, keep = [], 0.0 if gap_of is None else None, list(METRICS) + list(MEANS)
    for task in batch["dims"]["2d"]["tasks"]:
        report = gap_runs / task / gated / "report.json"
        if not all((task, k) in rows for k in (ungated, baseline)) or (gap_of is None and not report.is_file()):
            continue
        if gap_of is None:
            gate = json.loads(report.read_text())["safeguards"]["gate"]
            gap, ran = gate["gap"], gate["runs_second_stage"]
        else:
            gap, ran = gap_of(runs / task), False  # no gated run to compare with
        edits.append({"task": task, "seed": batch["settings"]["seed"], "category": rows[(task, baseline)]["category"],
                      "gap": gap,
                      "ungated": {m: rows[(task, ungated)].get(m) for m in keep},
                      "baseline": {m: rows[(task, baseline)].get(m) for m in keep}})
        if ran and (runs / task / gated / "result.npz").is_file():
            a, b = (np.load(runs / task / k / "result.npz")["V"] for k in (gated, ungated))
            check = max(check, float(np.abs(a - b).max()))
    return edits, check


def run(args):
    if not args.batch:
        raise SystemExit("error: --batch is needed (or --from-json)")
    edits, check, runs = [], 0.0, []
    for path in args.batch:
        batch = json.loads(path.read_text())
        gap_of = None
        if args.gaps_from_prior:
            from experiments.gate_signals import edit_gap

            model = batch["settings"].get("model") if args.prior == "tiny" else None
            gap_of = lambda folder, model=model: edit_gap(folder, args.baseline, model, args.prior)  # noqa: E731
        found, diff = batch_edits(batch, args.gated, args.ungated, args.baseline, args.gap_runs, gap_of)
        edits, runs = edits + found, runs + [batch["runs"]]
        check = None if diff is None or check is None else max(check, diff)
    if not edits:
        needs = f"{args.ungated} and {args.baseline}" + ("" if args.gaps_from_prior else f" and a gated run ({args.gated})")
        raise SystemExit(f"error: no edit of {', '.join(map(str, args.batch))} has {needs}")
    data = {"settings": {"batch": [str(b) for b in args.batch], "runs": runs, "gap_runs": args.gap_runs and str(args.gap_runs),
                         "gaps_from_prior": args.gaps_from_prior, "prior": args.prior,
                         "name": args.name, "gated": args.gated, "ungated": args.ungated,
                         "baseline": args.baseline, "thresholds": args.thresholds, "current": args.current},
            "check_max_vertex_difference": check, "edits": edits,
            "scores": [score(edits, t) for t in args.thresholds]}
    stem = args.out / args.name
    stem.parent.mkdir(parents=True, exist_ok=True)
    figure(edits, args.current, choose(data["scores"], args.current)["tau"], stem.with_suffix(".png"))
    return data, stem, stem.with_suffix(".png")


def figure(edits: list[dict], current: float, chosen: float, path: Path) -> None:
    """Per edit: the prior's gap (x) against how much the SecondStage changed each measure from L_h only's (y)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(5.2 * len(METRICS), 4.0))
    for ax, (m, name) in zip(axes, METRICS.items()):
        x = [e["gap"] for e in edits]
        y = [e["ungated"][m] - e["baseline"][m] for e in edits]
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.scatter(x, y, c=["tab:green" if v < -common.TIE else ("tab:red" if v > common.TIE else "0.5") for v in y], s=22)
        for xi, yi, e in zip(x, y, edits):
            ax.annotate(e["category"], (xi, yi), fontsize=6, xytext=(2, 2), textcoords="offset points")
        ax.axvline(current, color="k", ls="--", lw=0.8, label=f"threshold now ({current:g})")
        if not math.isclose(chosen, current):
            ax.axvline(chosen, color="tab:blue", ls=":", lw=1.0, label=f"chosen ({chosen:g})")
        ax.set_xlabel("gap: err(L_h result) / err(source) − 1")
        ax.set_ylabel(f"{name}: SecondStage − L_h only (below 0: better)")
        ax.legend(fontsize=7)
    fig.suptitle("The SecondStage against the prior's gap, per validation edit (green: closer than L_h only)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(data: dict) -> str:
    s = data["settings"]
    chosen = choose(data["scores"], s["current"])
    n = len(data["edits"])

    def counts(c):
        return f"{c['better']}/{c['tie']}/{c['worse']}"

    def fmt(v, f="{:.4f}"):
        return "–" if v is None else f.format(v)

    seeds = sorted({e["seed"] for e in data["edits"]})
    tasks = len({e["task"] for e in data["edits"]})
    lines = [f"# The 2D gate's threshold: {tasks} validation edits, seed{'s' if len(seeds) > 1 else ''} "
             f"{', '.join(map(str, seeds))} ({n} runs)", "",
             "Batches " + ", ".join(f"`{b}`" for b in s["batch"]) + ": gaps "
             + ("computed with each batch's prior weights from its L_h only result and the source (the gate's own "
                "error)" if s.get("gaps_from_prior") else f"from `{s['gated']}` runs"
                + (f" in `{s['gap_runs']}`" if s.get("gap_runs") else ""))
             + f", the SecondStage from `{s['ungated']}`, "
             f"against `{s['baseline']}`. A gate at tau keeps the SecondStage's result where gap >= tau and L_h only's "
             "elsewhere. " + ("Check: not made (no gated runs)." if data["check_max_vertex_difference"] is None else
                              "Check: a gated run that ran the SecondStage differs from the ungated run by at most "
                              f"{data['check_max_vertex_difference']:.1e} in any vertex coordinate (normalised units)."), "",
             "| threshold | SecondStages | Chamfer vs L_h only (better/tie/worse) | family vs L_h only | wins − losses "
             "| " + " | ".join(MEANS.values()) + " |",
             "|---|---|---|---|---|" + "---|" * len(MEANS)]
    for sc in data["scores"]:
        mark = (" (now)" if math.isclose(sc["tau"], s["current"]) else "") + (" **chosen**" if sc is chosen else "")
        tau = "none (no gate)" if sc["tau"] < -0.5 else f"{sc['tau']:g}"
        lines.append(f"| {tau}{mark} | {sc['runs']}/{n} | {counts(sc['chamfer_to_intended'])} | "
                     f"{counts(sc['family_distance'])} | {sc['net']:+d} | "
                     + " | ".join(fmt(sc['mean_' + m], "{:.3f}" if m != "chamfer_to_intended" else "{:.4f}")
                                  for m in MEANS) + " |")
    lines += ["", "Rule (fixed before the runs): most wins minus losses by Chamfer and family distance together; among "
              "equals the current threshold, else the highest.", "",
              "| edit | seed | gap | Chamfer: L_h only → SecondStage | family: L_h only → SecondStage |", "|---|---|---|---|---|"]
    for e in sorted(data["edits"], key=lambda e: (e["gap"], e["seed"])):
        lines.append(f"| {e['task']} | {e['seed']} | {e['gap']:+.1%} | " + " | ".join(
            f"{e['baseline'][m]:.4f} → {e['ungated'][m]:.4f}" for m in METRICS) + " |")
    lines += ["", f"![gap against effect]({s['name']}.png)", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    return common.write_md_json(parse(argv), run, table)


if __name__ == "__main__":
    sys.exit(main())
