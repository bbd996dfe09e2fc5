"""Does the embedded prior make deformations more plausible? APAP vs L_h only vs ARAP on APAP-Synth edits.

APAP-Synth edits have a known plausible answer build(θ'), so plausibility is measured, not guessed:

- handle error: mean distance of the handles to their targets (normalised units);
- distance to the intended shape build(θ'): 1 - silhouette IoU (2D) and symmetric Chamfer (2D and 3D);
- distance to the family: the same, minimised over the family's parameters (is it still a table at all);
- k-NN GIQA (k = 12) against renders of family samples drawn with the reference seeds.

    python experiments/synth_plausibility.py                 # 12 2D + 12 3D edits, embedded prior
    python experiments/synth_plausibility.py --quick         # 1 + 1 edits, reduced iterations
    python experiments/synth_plausibility.py --edits-2d 12 --edits-3d 12 --iters-second 300 --jobs 2

    # how strongly should the SDS term act? settings compared on validation edits, not the benchmark's
    python experiments/synth_plausibility.py --split validation --edits-2d 6 --edits-3d 3 --name sds_strength \
        --methods ours ours_lr2_3e-4 ours_wsds_0.3 ours_tmax_0.5 ours_tmax_0.3 ours_tmax_0.5_lr2_3e-4 lh_only arap --jobs 2

    # the table in results/ (the paper's settings and two chosen on the validation edits)
    python experiments/synth_plausibility.py --methods ours ours_tmax_0.5 ours_tmax_0.5_lr2_3e-4 lh_only arap --jobs 2

    # the tables again from the rows stored in the JSON: the command that wrote it, plus --from-json
    python experiments/synth_plausibility.py --methods ours ours_tmax_0.5 ours_tmax_0.5_lr2_3e-4 lh_only arap \
        --from-json experiments/results/synth_plausibility.json

Writes ``NAME.{md,csv,json}`` and ``NAME_{2d,3d}.png`` into ``--out`` (NAME: synth_plausibility): per
dimension a table of means, and per metric on how many edits each Alg. 1 method with SDS beats each
baseline (L_h only, ARAP).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from apap_mi.synth.benchmark import BENCHMARK_SEED_START, REFERENCE_SEEDS, VALIDATION_SEED_START  # noqa: E402
from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

METHOD_KEYS = ["ours", "lh_only", "arap"]
BASELINES = ("lh_only", "arap")
"""Methods without the SDS term: every other method is compared against each of them, edit by edit."""
QUICK = {"edits_2d": 1, "edits_3d": 1, "iters_first": 60, "iters_second": 40, "lora_steps": 10,
         "family_candidates": 6, "family_evals": 15, "n_reference": 48}
FULL = {"edits_2d": 12, "edits_3d": 12}
METRICS = {  # key -> (header, higher is better)
    "handle_error": ("handle err. ↓", False),
    "iou_distance_to_intended": ("1−IoU to intended ↓", False),
    "chamfer_to_intended": ("Chamfer to intended ↓", False),
    "family_distance": ("dist. to family ↓", False),
    "giqa": ("k-NN GIQA ↑", True),
}


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--edits-2d", type=int, help=f"2D edits (default {FULL['edits_2d']}; --quick {QUICK['edits_2d']})")
    p.add_argument("--edits-3d", type=int, help=f"3D edits (default {FULL['edits_3d']}; --quick {QUICK['edits_3d']})")
    common.add_synth_arguments(p)
    p.add_argument("--figure-edits", type=int, default=12, help="edits per figure (default 12)")
    p.add_argument("--methods", nargs="+", default=METHOD_KEYS, choices=sorted(common.METHODS),
                   help=f"methods to compare (default: {' '.join(METHOD_KEYS)})")
    p.add_argument("--split", choices=("benchmark", "validation"), default="benchmark",
                   help=f"edit seeds: benchmark (from {BENCHMARK_SEED_START}) or validation (from "
                   f"{VALIDATION_SEED_START}, for choosing settings)")
    p.add_argument("--name", default="synth_plausibility", help="stem of the written files")
    common.add_settings_arguments(p, QUICK)
    common.add_from_json_argument(p)
    return p.parse_args(argv)


def count(args, name: str) -> int:
    value = getattr(args, name)
    if value is None:
        value = QUICK[name] if args.quick else FULL[name]
    return value


WIN_COLUMNS = [Column("method", "Method", "{}"), Column("vs", "vs", "{}"), Column("metric", "metric", "{}"),
               Column("better", "better", "{}"), Column("tie", "tie", "{}"), Column("worse", "worse", "{}"),
               Column("n", "edits", "{}")]


def first_seed(split: str) -> int:
    return VALIDATION_SEED_START if split == "validation" else BENCHMARK_SEED_START


def run(args, methods: list[str]) -> tuple[dict, Path, dict[str, Path | None]]:
    """Run (or resume) the batch, score GIQA and draw a figure per dimension: (data, stem, figures)."""
    settings = common.settings_from_args(args, QUICK)
    seed = first_seed(args.split)
    tasks = {"2d": common.synth_tasks("2d", count(args, "edits_2d"), args.categories, first_seed=seed,
                                      planar_vertices=args.planar_vertices),
             "3d": common.synth_tasks("3d", count(args, "edits_3d"), args.categories, first_seed=seed)}
    root = args.runs / settings.tag()
    stem = common.output_stem(args.out, args.name, args.quick)
    statuses = common.run_batch(tasks["2d"] + tasks["3d"], methods, settings, root, backend=common.batch_backend(args),
                                progress=args.progress)
    extractor, ext_name = common.feature_extractor(args.features)
    data = {"settings": settings.describe(), "quick": args.quick, "machine": common.machine(), "features": ext_name,
            "runs": str(root), "statuses": statuses, "dims": {}}
    figures = {}
    for dim, dim_tasks in tasks.items():
        if not dim_tasks:
            continue
        rows = common.load_rows(root, dim_tasks, ["source", *methods, "intended"])
        refs = common.add_giqa(rows, root, common.reference_count(args, QUICK), extractor, ext_name)
        figures[dim] = common.comparison_figure(root, dim_tasks[: args.figure_edits], methods, figure_path(stem, dim))
        data["dims"][dim] = {"rows": rows, "references": refs, "tasks": [t.id for t in dim_tasks]}
    return data, stem, figures


def figure_path(stem: Path, dim: str) -> Path:
    return stem.with_name(f"{stem.name}_{dim}.png")


def dim_sections(dim: str, entry: dict, methods: list[str], figure: Path | None) -> tuple[list, dict, list[dict], list]:
    """(sections, JSON entry, summary, columns) of one dimension's rows."""
    rows = entry["rows"]
    keys = ["source", *methods, "intended"]
    metric_keys = [m for m in METRICS if not (dim == "3d" and m == "iou_distance_to_intended")] + ["wall_seconds"]
    summary = common.summarise(rows, keys, metric_keys)
    columns = [Column("label", "Method", "{}"), Column("n", "edits", "{}")]
    columns += [Column(m, METRICS[m][0], "{:.3f}" if m == "giqa" else "{:.4f}") for m in metric_keys if m in METRICS]
    columns += [Column("wall_seconds", "s / edit", "{:.0f}")]
    win_rows = []
    for method in (k for k in methods if k not in BASELINES):
        for other in (k for k in BASELINES if k in methods):
            for m in metric_keys:
                if m not in METRICS:
                    continue
                w = common.wins(rows, method, other, m, METRICS[m][1], tol=common.TIE)
                win_rows.append({"method": common.METHODS[method].label, "vs": common.METHODS[other].label,
                                 "metric": METRICS[m][0], **w})
    n = len(entry["tasks"])
    sections = [(f"{dim.upper()}: {n} edits", common.markdown_table(summary, columns)),
                (f"{dim.upper()}: each method with SDS against each baseline, per edit",
                 common.markdown_table(win_rows, WIN_COLUMNS)),
                (f"{dim.upper()}: per edit", per_edit_table(rows, dim, metric_keys, methods))]
    if figure is not None:
        sections.append(("", f"![{dim} edits]({figure.name}): columns source, "
                         + ", ".join(common.METHODS[k].label for k in methods) + ", intended shape."))
    failures = common.failure_lines(rows)
    if failures:
        sections.append((f"{dim.upper()}: failed runs", failures))
    stored = {"summary": summary, "wins": win_rows, **{k: v for k, v in entry.items() if k not in ("summary", "wins")}}
    return sections, stored, summary, columns


def report(args, data: dict, methods: list[str], figures: dict[str, Path | None]) -> tuple[str, list, dict, list, list]:
    """(title, sections, JSON, CSV rows, CSV columns) of a batch's results ``data``."""
    sections, csv_rows, columns_of = [], [], {}
    stored = {**data, "dims": {}}
    for dim, entry in data["dims"].items():
        dim_secs, stored["dims"][dim], summary, columns_of[dim] = dim_sections(dim, entry, methods, figures[dim])
        sections += dim_secs
        csv_rows += [{**s, "dim": dim} for s in summary]
    n_ref = common.reference_count(args, QUICK)
    machine = data["machine"]
    notes = "\n".join([
        f"- Inputs: APAP-Synth edits with {args.split} seeds from {first_seed(args.split)}, categories in turn.",
        f"- Settings: {common.settings_text(data['settings'], data['quick'])}.",
        "- 'Source (no edit)' and 'Intended build(θ')' are reference rows: what doing nothing and the known answer score.",
        "- Distances in the source's normalised units (Chamfer) or as 1 − IoU of silhouettes; the distance to the family "
        "compares shapes in their own unit box, the best of bounded searches started from θ and θ'.",
        f"- k-NN GIQA: k = 12, features `{data['features']}`, {n_ref} family renders per category (reference seeds "
        f"{REFERENCE_SEEDS.start}+), mean over the views of each shape; mean over edits ± standard error.",
        f"- Machine: {machine['processor']}, {machine['cpus']} CPUs, torch {machine['torch']}.",
    ])
    sections.insert(0, ("Setup", notes))
    csv_cols = [Column("dim", "dim", "{}")] + [c for c in columns_of.get("2d", columns_of.get("3d", []))]
    title = ("APAP-Synth plausibility: APAP vs L_h only vs ARAP" if methods == METHOD_KEYS else
             "APAP-Synth plausibility: " + " vs ".join(common.METHODS[k].label for k in methods))
    title = f"{title} ({args.split} edits)" if args.split != "benchmark" else title
    return title, sections, stored, csv_rows, csv_cols


def stored_methods(data: dict) -> list[str]:
    """The methods whose runs a stored JSON holds, in their order."""
    keys = dict.fromkeys(r["key"] for entry in data["dims"].values() for r in entry["rows"])
    return [k for k in keys if k not in ("source", "intended")]


def main(argv=None) -> int:
    args = parse(argv)
    methods = list(dict.fromkeys(args.methods))
    if args.from_json:
        data, stem = common.stored_data(args.from_json, args.out)
        if stored_methods(data) != methods:
            raise SystemExit(f"error: {args.from_json} holds runs of --methods {' '.join(stored_methods(data))}; "
                             "pass the flags of the command that wrote it")
        figures = {dim: common.stored_figure(figure_path(args.from_json.with_suffix(""), dim)) for dim in data["dims"]}
    else:
        data, stem, figures = run(args, methods)
    title, sections, stored, csv_rows, csv_cols = report(args, data, methods, figures)
    written = common.write_report(stem, title, sections, stored, csv_rows, csv_cols)
    print("\n\n".join(text for _, text in sections[1:4]))
    print("[experiments] wrote " + ", ".join(str(p) for p in written))
    return 0


def per_edit_table(rows: list[dict], dim: str, metric_keys: list[str], methods: list[str]) -> str:
    """One line per edit: the metric that decides 'more plausible' for each method side by side."""
    shown = [m for m in ("handle_error", "iou_distance_to_intended" if dim == "2d" else "chamfer_to_intended",
                         "family_distance", "giqa") if m in metric_keys]
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(r["task"], {})[r["key"]] = r
    head = ["edit"] + [f"{METRICS[m][0]} ({k})" for m in shown for k in methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for task, d in by.items():
        cells = [task]
        for m in shown:
            for k in methods:
                v = d.get(k, {}).get(m)
                cells.append("–" if v is None else (f"{v:.2f}" if m == "giqa" else f"{v:.4f}"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
