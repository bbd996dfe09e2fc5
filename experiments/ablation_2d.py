"""The supplementary's 2D ablation (Fig. "Ablation study for 2D mesh editing") as one image grid and a table.

Columns as the paper's: source, (1) L_h only, (2) L_h + L_SDS without LoRA, (3) SecondStage only (no
FirstStage), (4) ARAP init., (5) Poisson init., (6) Ours; we add the intended shape build(θ') of the
APAP-Synth edit. The table gives, per variant, k-NN GIQA and the APAP-Synth plausibility metrics.

    python experiments/ablation_2d.py            # 9 APAP-Synth 2D edits (one per category), embedded prior
    python experiments/ablation_2d.py --quick    # 2 edits, reduced iterations

Runs are shared with ``table1_giqa.py`` when the settings match (same run folders), so running both
costs only the two extra variants. Writes ``ablation_2d.{md,csv,json}`` and ``ablation_2d.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

METHOD_KEYS = ["lh_only", "no_lora", "second_only", "arap_init", "poisson_init", "ours"]
QUICK = {"edits": 2, "iters_first": 60, "iters_second": 60, "lora_steps": 10,
         "family_candidates": 6, "family_evals": 15, "n_reference": 48}
FULL_EDITS = 9
N_REFERENCE = 200


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--edits", type=int, help=f"APAP-Synth 2D edits (default {FULL_EDITS}; --quick {QUICK['edits']})")
    p.add_argument("--categories", nargs="+", help="APAP-Synth categories (default: all)")
    p.add_argument("--n-reference", type=int, help=f"family renders per category for GIQA (default {N_REFERENCE})")
    p.add_argument("--features", help="TorchScript feature network for GIQA (default: HOG + colour layout)")
    p.add_argument("--planar-vertices", type=int, default=3000, help="vertices of APAP-Synth 2D meshes (default 3000)")
    p.add_argument("--out", type=Path, default=common.RESULTS, help="where the table and figure go")
    p.add_argument("--resolution-figure", type=int, default=160, help="pixels per figure cell (default 160)")
    common.add_settings_arguments(p, QUICK)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    settings = common.settings_from_args(args, QUICK)
    n = args.edits or (QUICK["edits"] if args.quick else FULL_EDITS)
    tasks = common.synth_tasks("2d", n, args.categories, planar_vertices=args.planar_vertices)
    root = args.runs / settings.tag()
    statuses = common.run_batch(tasks, METHOD_KEYS, settings, root, jobs=args.jobs, progress=args.progress)
    keys = ["source", *METHOD_KEYS, "intended"]
    rows = common.load_rows(root, tasks, keys)
    extractor, ext_name = common.feature_extractor(args.features)
    refs = common.add_giqa(rows, root, args.n_reference or (QUICK["n_reference"] if args.quick else N_REFERENCE),
                           extractor, ext_name)
    metric_keys = ["giqa", "handle_error", "iou_distance_to_intended", "chamfer_to_intended", "family_distance",
                   "wall_seconds"]
    summary = common.summarise(rows, keys, metric_keys)
    columns = [Column("label", "Variant", "{}"), Column("n", "edits", "{}"), Column("giqa", "k-NN GIQA ↑", "{:.3f}"),
               Column("handle_error", "handle err. ↓"), Column("iou_distance_to_intended", "1−IoU to intended ↓"),
               Column("chamfer_to_intended", "Chamfer to intended ↓"), Column("family_distance", "dist. to family ↓"),
               Column("wall_seconds", "s / edit", "{:.0f}")]

    cells, labels = [], []
    for t in tasks:
        if (root / t.id / "case.npz").is_file():
            inst = common.load_instance(root / t.id)
            cells.append(common.comparison_row(inst, [common.load_result(root, t.id, k) for k in METHOD_KEYS],
                                               args.resolution_figure))
            labels.append(t.id.replace("_", "\n", 2))
    figure = None
    stem = common.output_stem(args.out, "ablation_2d", args.quick)
    if cells:
        cols = ["source"] + [common.METHODS[k].label for k in METHOD_KEYS] + ["intended build(theta')"]
        figure = common.save_png(stem.with_suffix(".png"), common.label_grid(cells, cols, labels))

    notes = "\n".join([
        f"- Inputs: {len(tasks)} APAP-Synth 2D edits (benchmark seeds from {common.BENCHMARK_SEED_START}).",
        f"- Settings: {common.settings_text(settings, args.quick)}.",
        f"- k-NN GIQA: k = 12, features `{ext_name}`, references "
        + ", ".join(f"{k} ({v})" for k, v in refs.items()) + ". Mean over edits ± standard error.",
        "- The paper shows this ablation as pictures only (supplementary); its Table 1 scores rows (1), (4), (5), (6).",
        f"- Machine: {common.machine()['processor']}, {common.machine()['cpus']} CPUs.",
    ])
    failures = [f"- {r['task']} / {r['key']}: {r.get('error')}" for r in rows if r.get("status") == "failed"]
    sections = [("", common.markdown_table(summary, columns)), ("Notes", notes)]
    if failures:
        sections.append(("Failed runs", "\n".join(failures)))
    if figure is not None:
        sections.append(("Figure", f"![ablation grid]({figure.name})"))
    data = {"summary": summary, "rows": rows, "settings": settings.describe(), "quick": args.quick,
            "references": refs, "features": ext_name, "machine": common.machine(), "runs": str(root),
            "statuses": statuses}
    written = common.write_report(stem, "Ablation for 2D mesh editing", sections, data,
                                  summary, columns)
    print(common.markdown_table(summary, columns))
    print("[experiments] wrote " + ", ".join(str(p) for p in written + ([figure] if figure else [])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
