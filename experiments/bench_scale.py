"""Real-size meshes: time per stage and per iteration part, and peak memory, at 10k / 40k / 160k vertices,
the code of this tree side by side with a previous revision's in one run.

Each case is an icosphere stretched to an ellipsoid 1 : 0.8 : 0.6 (``bench_poisson.ellipsoid_mesh``;
subdivisions 5, 6, 7: 10,242 / 40,962 / 163,842 vertices), its top vertex moved up by 0.1 (normalised
units), its bottom vertex the anchor. It runs the embedded prior's default edit (``apap-mi deform`` with
no flags) but for the iteration counts, under the object name 'vase': a name the embedded prior knows,
so that the SecondStage runs (an unknown name would skip it, which is not the cost being measured).

Every (size, code) pair runs in a fresh process, so its peak memory (``ru_maxrss``) is its own; the
previous revision (``--baseline REV``, exported with ``git archive``) and this tree alternate per
size, so that what else the machine does slows both alike. Each process reports:

- ``factorise``: building the Poisson system of Eqn. 4 (operators, A, its Cholesky factor), alone;
- the whole ``deform`` call with ``--iters-first`` / ``--iters-second`` iterations (outputs included,
  optim.gif frames every 10 iterations as a user run writes them), each stage's total and its parts
  (solve / render / prior / backward / step, from ``report.json``);
- ``full run (est.)``: the deform call with the preset's M = 300 and N = 1000 iterations, estimated as
  the measured call plus the missing iterations at the measured per-iteration times;
- the final vertices, so that the two codes' results are compared (max |dV|, normalised units).

    python experiments/bench_scale.py                          # 10k, 40k, 160k; baseline = the code before the
                                                               # real-size work
    python experiments/bench_scale.py --sizes 5 6 --baseline none
    python experiments/bench_scale.py --full --sizes 7 --baseline none   # the real 300 + 1000 iterations

Writes ``bench_scale.{md,json}`` into ``--out`` (``bench_scale_full.*`` with --full).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
if "--code-root" in sys.argv:  # a child measuring another revision: its apap_mi ahead of this tree's
    sys.path.insert(0, sys.argv[sys.argv.index("--code-root") + 1])

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

BASELINE = "999ae23"
"""The code before the real-size work (the merge that precedes it on main)."""
PARTS = ("solve", "render", "prior", "backward", "step")
FULL = {"iters_first": 300, "iters_second": 1000}
GOAL_SECONDS, GOAL_GB = 300.0, 4.0  # a full 3D default edit of ~160k vertices


def scale_case(subdivisions: int):
    """(mesh, edit) of one size: the ellipsoid named 'vase', its top vertex up by 0.1, its bottom the anchor.

    Built here rather than imported from ``bench_poisson``: the children of a ``--baseline`` run import
    this module with an older ``apap_mi``, which ``bench_poisson`` may outgrow."""
    import numpy as np
    import trimesh

    from apap_mi.edit import Edit
    from apap_mi.geometry import Mesh, normalize

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh = normalize(Mesh(np.asarray(m.vertices) * np.array([1.0, 0.8, 0.6]), np.asarray(m.faces), name="vase"))
    top, bottom = int(np.argmax(mesh.V[:, 1])), int(np.argmin(mesh.V[:, 1]))
    return mesh, Edit([top], mesh.V[[top]] + [0.0, 0.1, 0.0], [bottom], mesh.V[[bottom]])


def child(args) -> int:
    """One (size, code) case in this process: its measurements to ``args.json``."""
    import resource

    import numpy as np

    import apap_mi
    from apap_mi.deform import DeformConfig, deform
    from apap_mi.geometry import PoissonSystem

    mesh, edit = scale_case(args.child)
    t0 = time.perf_counter()
    PoissonSystem(mesh.V, mesh.F, edit.anchor_ids)
    factorise = time.perf_counter() - t0
    settings = json.loads(args.settings)
    config = DeformConfig(prior="tiny", object_name="vase", **settings)
    with tempfile.TemporaryDirectory(prefix="apap_bench_scale_") as tmp:
        t0 = time.perf_counter()
        result = deform(mesh, edit, config, out_dir=tmp, progress=args.progress)
        wall = time.perf_counter() - t0
        report = json.loads((Path(tmp) / "report.json").read_text())
    usage = resource.getrusage(resource.RUSAGE_SELF)
    np.save(args.json + ".V.npy", result.mesh.V)
    out = {"code": str(Path(apap_mi.__file__).resolve().parents[1]), "subdivisions": args.child,
           "vertices": len(mesh.V), "faces": len(mesh.F), "factorise_s": factorise, "deform_s": wall,
           "seconds": report["seconds"], "iterations": report["iterations"], "lora": report.get("lora"),
           "config": report["config"], "handle_error_after": result.handle_error_after,
           "peak_rss_gb": usage.ru_maxrss / 2**20, "cpu_s": usage.ru_utime + usage.ru_stime,
           "load_average_end": os.getloadavg()}
    Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def export_revision(rev: str, into: Path) -> Path:
    """The ``apap_mi`` package of revision ``rev`` (``git archive``) under ``into``; its root."""
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev, "apap_mi"], capture_output=True)
    if archive.returncode != 0:
        raise SystemExit(f"error: --baseline {rev}: {archive.stderr.decode().strip()} (a clone with the history "
                         "is needed; --baseline none measures this tree only)")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def run_case(subdivisions: int, code_root: Path | None, label: str, settings: dict, progress: bool) -> dict:
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        out_json = Path(tmp) / "case.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(subdivisions), "--json", str(out_json),
               "--settings", json.dumps(settings)]
        if code_root is not None:
            cmd += ["--code-root", str(code_root)]
        if progress:
            cmd.append("--progress")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=not progress, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"error: the {label} case at {subdivisions} subdivisions failed:\n{proc.stderr or ''}")
        r = json.loads(out_json.read_text())
        r["V"] = np.load(str(out_json) + ".V.npy")
    r["label"], r["process_s"] = label, time.perf_counter() - t0
    print(f"[bench_scale] {label:8} {r['vertices']:7d} V: deform {r['deform_s']:.1f} s, "
          f"peak {r['peak_rss_gb']:.2f} GB", flush=True)
    return r


def row_of(r: dict) -> dict:
    """A table row: setup, per-iteration times per stage and part, the estimated full run."""
    s1, s2 = r["seconds"].get("stage1", {}), r["seconds"].get("stage2", {})
    n1, n2 = r["iterations"]["first"], r["iterations"]["second"]
    it1 = s1.get("total", 0.0) / n1 if n1 else 0.0
    it2 = s2.get("total", 0.0) / n2 if n2 else 0.0
    outside = r["deform_s"] - s1.get("total", 0.0) - s2.get("total", 0.0)  # LoRA, setup, final solve, outputs
    row = {"code": r["label"], "vertices": r["vertices"], "factorise_s": r["factorise_s"],
           "lora_s": (r["lora"] or {}).get("seconds"), "outside_s": outside, "stage1_it_s": it1, "stage2_it_s": it2,
           "stage1_s_300": 300 * it1, "full_s": outside + FULL["iters_first"] * it1 + FULL["iters_second"] * it2,
           "peak_gb": r["peak_rss_gb"], "measured_its": f"{n1}+{n2}", "deform_s": r["deform_s"],
           "cpu_share": r["cpu_s"] / r["process_s"], "load": r["load_average_end"][0]}
    for k in PARTS:
        row[f"s2_{k}"] = s2.get(k, 0.0) / n2 if n2 else None
        row[f"s1_{k}"] = s1.get(k, 0.0) / n1 if n1 and k in s1 else None
    return row


COLUMNS = [Column("vertices", "vertices", "{}"), Column("code", "code", "{}"),
           Column("factorise_s", "factorise s", "{:.2f}"), Column("lora_s", "LoRA s", "{:.1f}"),
           Column("outside_s", "outside the stages s", "{:.1f}"), Column("stage1_it_s", "stage 1 s/it", "{:.4f}"),
           Column("stage2_it_s", "stage 2 s/it", "{:.3f}"), Column("full_s", "full run s (est.)", "{:.0f}"),
           Column("peak_gb", "peak GB", "{:.2f}")]
PART_COLUMNS = [Column("vertices", "vertices", "{}"), Column("code", "code", "{}")] + [
    Column(f"s1_{k}", f"1: {k}", "{:.4f}") for k in ("solve", "backward", "step")] + [
    Column(f"s2_{k}", f"2: {k}", "{:.3f}") for k in PARTS] + [
    Column("cpu_share", "CPU s / wall s", "{:.2f}"), Column("load", "load avg", "{:.1f}")]
RATIO_COLUMNS = [Column("vertices", "vertices", "{}"), Column("factorise", "factorise", "{:.2f}x"),
                 Column("stage1_it", "stage 1 iteration", "{:.2f}x"), Column("stage2_it", "stage 2 iteration", "{:.2f}x"),
                 Column("full", "full run (est.)", "{:.2f}x"), Column("max_dV", "max |dV| of the results", "{:.1e}")]


def ratios(rows: list[dict], results: list[dict]) -> list[dict]:
    """Baseline / this tree per size (> 1: this tree is faster), and how far apart their results are."""
    import numpy as np

    out = []
    for n in sorted({r["vertices"] for r in rows}):
        pair = {r["code"]: (r, res) for r, res in zip(rows, results) if r["vertices"] == n}
        if len(pair) < 2:
            continue
        (b, bres), (c, cres) = pair["baseline"], pair["this"]
        out.append({"vertices": n, "factorise": b["factorise_s"] / c["factorise_s"],
                    "stage1_it": b["stage1_it_s"] / c["stage1_it_s"], "stage2_it": b["stage2_it_s"] / c["stage2_it_s"],
                    "full": b["full_s"] / c["full_s"], "max_dV": float(np.abs(bres["V"] - cres["V"]).max())})
    return out


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", nargs="+", type=int, default=[5, 6, 7], help="icosphere subdivisions (default 5 6 7)")
    p.add_argument("--baseline", default=BASELINE, help=f"revision to compare with (default {BASELINE}); 'none': skip")
    p.add_argument("--iters-first", type=int, default=30, help="FirstStage iterations measured (default 30)")
    p.add_argument("--iters-second", type=int, default=20, help="SecondStage iterations measured (default 20)")
    p.add_argument("--full", action="store_true", help="the preset's M = 300, N = 1000 (the real full run)")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    p.add_argument("--code-root", help=argparse.SUPPRESS)
    p.add_argument("--json", help=argparse.SUPPRESS)
    p.add_argument("--settings", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.child is not None:
        return child(args)
    settings = {} if args.full else {"iters_first": args.iters_first, "iters_second": args.iters_second}
    results = []
    with tempfile.TemporaryDirectory(prefix="apap_baseline_") as tmp:
        base = export_revision(args.baseline, Path(tmp)) if args.baseline != "none" else None
        for s in args.sizes:
            if base is not None:
                results.append(run_case(s, base, "baseline", settings, args.progress))
            results.append(run_case(s, None, "this", settings, args.progress))
    rows = [row_of(r) for r in results]
    ratio_rows = ratios(rows, results)
    m = common.machine()
    notes = "\n".join([
        f"- Baseline: revision `{args.baseline}` (its `apap_mi/`, run by this script); 'this': the tree the script is in.",
        f"- Measured iterations per case: {rows[0]['measured_its'] if rows else '?'} (FirstStage + SecondStage)"
        + ("" if args.full else "; 'full run s (est.)' adds the preset's remaining iterations (M = 300, N = 1000) at "
           "the measured per-iteration times to the measured call") + ".",
        "- 'outside the stages': the deform call less both stages: building the problem (factorisation included), "
        "the instance LoRA, the final solve and checks, the output files.",
        f"- Goal (issue: real-size meshes): a full default 3D edit of ~160k vertices in <= {GOAL_SECONDS:.0f} s, "
        f"<= {GOAL_GB:.0f} GB.",
        f"- Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']}; the two codes alternate per size, "
        "so other load slows both alike (CPU share and load average per process in the second table).",
    ])
    sections = [("", common.markdown_table(rows, COLUMNS)),
                ("Per iteration, by part (seconds)", common.markdown_table(rows, PART_COLUMNS))]
    if ratio_rows:
        sections.append(("Baseline / this (> 1: this is faster)", common.markdown_table(ratio_rows, RATIO_COLUMNS)))
    sections.append(("Notes", notes))
    data = {"rows": rows, "ratios": ratio_rows, "baseline": args.baseline, "settings": settings, "machine": m,
            "runs": [{k: v for k, v in r.items() if k != "V"} for r in results]}
    stem = args.out / ("bench_scale_full" if args.full else "bench_scale")
    written = common.write_report(stem, "Benchmark: real-size meshes", sections, data)
    for heading, text in sections[:-1]:
        print(("## " + heading + "\n") if heading else "", text, sep="")
    print("[experiments] wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
