"""Wall time and peak memory of full default APAP edits with the embedded prior on this machine.

Two cases, each run in a fresh process so its peak memory is its own:

- 2d: the APAP-Synth 2D table (benchmark seed 20000, edit 'taller'), about 5k faces;
- 3d: the APAP-Synth 3D table (same seed and edit), about 11k faces.

Alg. 1 runs with the embedded prior's preset (``apap_mi.presets``: the paper's M, N and LoRA steps, the
embedded prior's render resolution) unless flags reduce them. The table gives the LoRA time, each stage's
total and its breakdown from ``report.json`` (solve / render / prior / backward / step), the whole
``deform`` call, and the peak resident memory of the process (``resource.getrusage``, which includes
the interpreter, torch and Dr.Jit). Goals: 2D <= 2 min, 3D <= 4 min, <= 4 GB.

``--compare`` runs several variants of the same edits side by side, interleaved (case by case, repeat
by repeat), so that a shared, noisy machine slows them alike; a ratio table gives each variant's median
wall time over the first variant's, per case. A variant is ``label:field=value[,field=value]`` with
DeformConfig fields (values as JSON, else strings), e.g. ``threads1:torch_threads=1``.

    python experiments/bench_deform.py                   # both cases, the embedded prior's defaults
    python experiments/bench_deform.py --quick           # 20 + 20 iterations, 5 LoRA steps (a check)
    python experiments/bench_deform.py --cases 2d --compare threads1:torch_threads=1 threads2:torch_threads=2 \
        --repeats 2 --name bench_threads                 # two settings, side by side
    python experiments/bench_deform.py --from-json experiments/results/bench_deform.json   # the table again

Writes ``bench_deform.{md,json}`` (``bench_deform_quick.*`` with --quick; ``--name`` for another stem) into
``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

CASES = {"2d": ("table", 20000, "taller", "2d"), "3d": ("table", 20000, "taller", "3d")}
GOALS = {"2d": 120.0, "3d": 240.0}
"""Wall-time goals (seconds) of the whole deform call (the embedded prior's issue: 2 and 4 minutes)."""
MEMORY_GOAL_GB = 4.0
QUICK = {"iters_first": 20, "iters_second": 20, "lora_steps": 5}
BREAKDOWN = ("solve", "render", "prior", "backward", "step")


def child(args) -> int:
    """Run one case in this process and write its measurements to ``args.json``."""
    import resource

    from apap_mi.deform import DeformConfig, deform
    from apap_mi.synth import make_edit

    category, seed, edit_name, dim = CASES[args.child]
    t0 = time.perf_counter()
    e = make_edit(category, seed, edit_name, dim)
    build_seconds = time.perf_counter() - t0
    settings = json.loads(args.settings)
    config = DeformConfig(**settings, frame_every=args.frame_every)
    with tempfile.TemporaryDirectory(prefix="apap_bench_") as tmp:
        t0 = time.perf_counter()
        result = deform(e.source, e.to_edit(), config, out_dir=tmp, progress=args.progress)
        wall = time.perf_counter() - t0
        report = json.loads((Path(tmp) / "report.json").read_text())
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_seconds = usage.ru_utime + usage.ru_stime
    out = {
        "case": args.child, "category": category, "seed": seed, "edit": edit_name,
        "vertices": len(e.source.V), "faces": len(e.source.F), "build_seconds": build_seconds,
        "deform_seconds": wall, "seconds": report["seconds"], "lora": report.get("lora"),
        "config": report["config"], "prior": report["prior"], "iterations": report["iterations"],
        "handle_error_before": result.handle_error_before, "handle_error_after": result.handle_error_after,
        "peak_rss_gb": peak_kib / 2**20, "torch_threads": config_threads(report["config"]),
        # Other processes on the machine slow a run down: the load average and the CPU time this process
        # got (cpu_seconds / deform_seconds near the thread count means it had the cores to itself).
        "load_average_end": os.getloadavg(), "cpu_seconds": cpu_seconds,
    }
    Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def config_threads(config: dict):
    """Torch threads during the optimisation: the config's, else deform's default (torch's own setting)."""
    if config.get("torch_threads") is not None:
        return config["torch_threads"]
    import torch

    return torch.get_num_threads()


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), default=sorted(CASES))
    p.add_argument("--prior", choices=("tiny", "none"), default="tiny", help="the embedded prior (default)")
    p.add_argument("--model", help="a train-prior folder instead of the shipped weights")
    p.add_argument("--iters-first", type=int)
    p.add_argument("--iters-second", type=int)
    p.add_argument("--lora-steps", type=int)
    p.add_argument("--frame-every", type=int, default=10, help="optim.gif frames as a user run writes them (default 10)")
    p.add_argument("--quick", action="store_true", help=f"reduced iterations {QUICK}")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--compare", nargs="+", type=parse_variant, metavar="LABEL:FIELD=VALUE,...",
                   help="variants to run side by side (DeformConfig fields), the first one the reference of the ratios")
    p.add_argument("--repeats", type=int, default=1, help="runs of each case and variant, interleaved (default 1)")
    p.add_argument("--name", help="stem of the output files (default bench_deform, bench_deform_quick with --quick)")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    p.add_argument("--child", choices=sorted(CASES), help=argparse.SUPPRESS)
    p.add_argument("--json", help=argparse.SUPPRESS)
    common.add_from_json_argument(p)
    p.add_argument("--settings", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def parse_variant(text: str) -> tuple[str, dict]:
    """``label:field=value,...`` -> (label, {field: value}); values are read as JSON where they parse."""
    from apap_mi.deform import DeformConfig

    label, sep, body = text.partition(":")
    if not sep or not label:
        raise argparse.ArgumentTypeError(f"a variant is LABEL:FIELD=VALUE[,FIELD=VALUE], got {text!r}")
    fields = {f.name for f in dataclasses.fields(DeformConfig)}
    overrides = {}
    for item in filter(None, body.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key not in fields:
            raise argparse.ArgumentTypeError(f"{item!r} in {text!r}: expected FIELD=VALUE with a DeformConfig field")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return label, overrides


def run_cases(args, settings: dict, variants: list[tuple[str, dict]] | None = None) -> list[dict]:
    """Each case (and variant, repeat) in a fresh process (so its peak memory is its own), interleaved:
    the children's measurements, each with its "variant" label."""
    results = []
    jobs = [(case, label, extra) for _ in range(args.repeats) for case in args.cases
            for label, extra in (variants or [(None, {})])]
    for case, label, extra in jobs:
        with tempfile.TemporaryDirectory() as tmp:
            out_json = Path(tmp) / "bench.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", case, "--json", str(out_json),
                   "--settings", json.dumps({**settings, **extra}), "--frame-every", str(args.frame_every)]
            if args.progress:
                cmd.append("--progress")
            print(f"[bench_deform] {case}: {' '.join(cmd[2:4])} ...", flush=True)
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=not args.progress, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"error: the {case} case failed:\n{proc.stderr if proc.stderr else ''}")
            r = json.loads(out_json.read_text())
            r["process_seconds"] = time.perf_counter() - t0
        if label is not None:
            r["variant"], r["variant_settings"] = label, extra
        results.append(r)
        name = case if label is None else f"{case} {label}"
        print(f"[bench_deform] {name}: {r['faces']} faces, deform {r['deform_seconds']:.0f} s, "
              f"peak {r['peak_rss_gb']:.2f} GB", flush=True)
    return results


def table_row(r: dict) -> dict:
    """One line of the table from a child's measurements."""
    s = r["seconds"]
    row = {"case": r["case"], **({"variant": r["variant"]} if "variant" in r else {}), "faces": r["faces"],
           "M": r["iterations"]["first"], "N": r["iterations"]["second"],
           "lora_steps": r["config"]["lora_steps"], "resolution": r["config"]["resolution"],
           "lora_s": (r["lora"] or {}).get("seconds"),
           "stage1_s": s.get("stage1", {}).get("total"), "stage2_s": s.get("stage2", {}).get("total"),
           "total_s": r["deform_seconds"], "goal_s": GOALS[r["case"]], "peak_gb": r["peak_rss_gb"]}
    stage2 = s.get("stage2", {})
    for k in BREAKDOWN:
        row[f"s2_{k}"] = stage2.get(k)
    n2 = max(row["N"], 1)
    row["s2_per_iter"] = stage2.get("total", 0.0) / n2 if row["N"] else None
    row["time_goal"] = "met" if row["total_s"] <= row["goal_s"] else "missed"
    row["load_1min"] = r["load_average_end"][0] if "load_average_end" in r else None
    row["cpu_share"] = r["cpu_seconds"] / r["process_seconds"] if "cpu_seconds" in r else None
    row["memory_goal"] = "met" if row["peak_gb"] <= MEMORY_GOAL_GB else "missed"
    return row


COLUMNS = [Column("case", "case", "{}"), Column("faces", "faces", "{}"), Column("M", "M", "{}"), Column("N", "N", "{}"),
           Column("lora_steps", "LoRA steps", "{}"), Column("resolution", "render px", "{}"),
           Column("lora_s", "LoRA s", "{:.1f}"), Column("stage1_s", "stage 1 s", "{:.1f}"),
           Column("stage2_s", "stage 2 s", "{:.1f}"), Column("total_s", "deform s", "{:.1f}"),
           Column("goal_s", "goal s", "{:.0f}"), Column("time_goal", "time goal", "{}"),
           Column("peak_gb", "peak GB", "{:.2f}"), Column("memory_goal", "≤ 4 GB", "{}")]
BREAKDOWN_COLUMNS = [Column("case", "case", "{}"), Column("load_1min", "load avg (end)", "{:.1f}"),
                     Column("cpu_share", "CPU s / wall s", "{:.2f}"),
                     Column("s2_per_iter", "stage 2 s / iter", "{:.3f}")] + [
    Column(f"s2_{k}", f"{k} s", "{:.1f}") for k in BREAKDOWN]


VARIANT_COLUMN = Column("variant", "variant", "{}")
RATIO_COLUMNS = [Column("case", "case", "{}"), VARIANT_COLUMN, Column("settings", "settings", "{}"),
                 Column("runs", "runs", "{}"), Column("median_s", "median deform s", "{:.1f}"),
                 Column("median_s2_per_iter", "median stage 2 s / iter", "{:.3f}"),
                 Column("ratio", "wall time / first variant's", "{:.2f}")]


def ratio_rows(rows: list[dict], variants: list[tuple[str, dict]]) -> list[dict]:
    """Per case and variant: the median wall time and its ratio to the first variant's median."""
    out = []
    for case in dict.fromkeys(r["case"] for r in rows):
        reference = None
        for label, extra in variants:
            mine = [r for r in rows if r["case"] == case and r.get("variant") == label]
            median = float(np.median([r["total_s"] for r in mine]))
            per_iter = [r["s2_per_iter"] for r in mine if r["s2_per_iter"] is not None]
            reference = median if reference is None else reference
            out.append({"case": case, "variant": label, "settings": extra or "-", "runs": len(mine),
                        "median_s": median, "median_s2_per_iter": float(np.median(per_iter)) if per_iter else None,
                        "ratio": median / reference})
    return out


def report(data: dict, frame_every: int) -> tuple[list[tuple[str, str]], dict]:
    """(sections of the Markdown, the JSON) of the measurements ``data`` (its "runs", settings, machine)."""
    rows = [table_row(r) for r in data["runs"]]
    variants = [tuple(v) for v in data.get("variants") or []]
    columns, breakdown = COLUMNS, BREAKDOWN_COLUMNS
    if variants:
        columns = columns[:1] + [VARIANT_COLUMN] + columns[1:]
        breakdown = breakdown[:1] + [VARIANT_COLUMN] + breakdown[1:]
    settings, machine, results = data["settings"], data["machine"], data["runs"]
    notes = "\n".join([
        f"- Prior: `{settings['prior']}` (weights {data['weights']}); settings beyond the paper's defaults: "
        f"{ {k: v for k, v in settings.items() if k not in ('prior', 'model')} or 'none'}"
        + (" (--quick: NOT the full default edit)" if data["quick"] else "") + ".",
        f"- 'deform s' is the whole `deform` call (LoRA, both stages, final solve, output files with optim.gif "
        f"frames every {frame_every} iterations); building the edit is not included.",
        "- Peak memory: `ru_maxrss` of the process that ran the case (Python, torch, Dr.Jit and the mesh).",
        f"- Machine: {machine['processor']}, {machine['cpus']} CPUs, torch {machine['torch']}, "
        f"torch threads during the optimisation {sorted({r['torch_threads'] for r in results}) if results else '?'}; "
        "other processes may share the CPUs (see the load average and the CPU share).",
    ] + ([f"- Variants, run interleaved ({data.get('repeats', 1)} of each per case): "
          + "; ".join(f"`{label}` {extra or 'the defaults'}" for label, extra in variants) + "."] if variants else []))
    sections = [("", common.markdown_table(rows, columns)),
                ("Stage 2 breakdown", common.markdown_table(rows, breakdown)), ("Notes", notes)]
    if variants:
        sections.insert(0, ("Side by side", common.markdown_table(ratio_rows(rows, variants), RATIO_COLUMNS)))
    return sections, {"rows": rows, **{k: v for k, v in data.items() if k != "rows"}}


def main(argv=None) -> int:
    args = parse(argv)
    if args.child:
        return child(args)
    if args.from_json:
        data, stem = common.stored_data(args.from_json, args.out)
    else:
        settings = {"prior": args.prior, "model": args.model}
        for name in ("iters_first", "iters_second", "lora_steps"):
            value = getattr(args, name)
            if value is None and args.quick:
                value = QUICK[name]
            if value is not None:
                settings[name] = value
        fingerprint = common.RunSettings(prior=args.prior, model=args.model).fingerprint()
        results = run_cases(args, settings, args.compare)
        data = {"runs": results, "settings": settings, "weights": fingerprint, "quick": args.quick,
                "goals": {"seconds": GOALS, "memory_gb": MEMORY_GOAL_GB}, "machine": common.machine()}
        if args.compare:
            data.update(variants=args.compare, repeats=args.repeats)
        stem = args.out / (args.name or ("bench_deform_quick" if args.quick else "bench_deform"))
    sections, stored = report(data, args.frame_every)
    written = common.write_report(stem, "Benchmark: full APAP edits with the embedded prior", sections, stored)
    print(sections[0][1])
    print("[experiments] wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
