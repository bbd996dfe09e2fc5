"""Meshes the embedded prior does not know: does the SecondStage keep them, or pull them towards its families?

The embedded prior was trained on nine furniture and container families. The cases of
:mod:`apap_mi.synth.outside` are what users bring instead: animals, figures, tools, a scan-like blob,
and 2D meshes made by ``apap-mi mesh2d`` from silhouette images (one small edit each). Every method's
result is compared with the L_h-only result (the FirstStage alone), which keeps the shape by
construction:

- silhouette IoU with the L_h-only result over the optimisation's views (1 = the same outline);
- the largest vertex distance from the L_h-only result, in bounding-box diagonals (a vanished part
  moves far);
- an independent judge the prior was never trained on: the cosine similarity of ImageNet
  EfficientNet-Lite0 features of the result's canonical renders to those of the source (is it still
  the same object?);
- the handle error, and for Alg. 1 the trust region's alpha (``apap_mi.trust``) from report.json.

    python experiments/outside_family.py --jobs 2                       # every case, 2D and 3D
    python experiments/outside_family.py --dims 2d --methods ours ours_no_skip ours_paper lh_only arap
    python experiments/outside_family.py --quick                         # 1 + 1 cases, reduced iterations

Writes ``outside_family.{md,csv,json}`` and ``outside_family_{2d,3d}.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

METHOD_KEYS = ["ours", "ours_no_skip", "lh_only", "arap"]
REFERENCE = "lh_only"
QUICK = {"cases": 1, "iters_first": 60, "iters_second": 40, "lora_steps": 10, "family_candidates": 6,
         "family_evals": 15}
MIN_IOU = 0.9
"""The issue's bar: silhouette IoU with the L_h-only result at least this on small edits."""

COLUMNS = [Column("task", "case", "{}"), Column("label", "method", "{}"),
           Column("iou_vs_lh", "IoU vs L_h only ↑", "{:.3f}"),
           Column("max_move", "max move vs L_h only (diag.) ↓", "{:.3f}"),
           Column("similarity", "EffNet sim. to source ↑", "{:.3f}"),
           Column("handle_error", "handle err. ↓", "{:.4f}"),
           Column("alpha", "trust alpha", "{:.2f}"), Column("wall_seconds", "s", "{:.0f}")]


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dims", nargs="+", default=["2d", "3d"], choices=("2d", "3d"))
    p.add_argument("--cases", type=int, help="at most this many cases per dimension (default: all)")
    p.add_argument("--names", nargs="+", help="only the cases with these names (apap_mi.synth.outside)")
    p.add_argument("--methods", nargs="+", default=METHOD_KEYS, choices=sorted(common.METHODS))
    p.add_argument("--name", default="outside_family", help="stem of the written files")
    common.add_settings_arguments(p, QUICK)
    p.add_argument("--out", type=Path, default=common.RESULTS, help="where the tables and figures go")
    return p.parse_args(argv)


@dataclass(frozen=True)
class OutsideTask(common.FileTask):
    """A case of :mod:`apap_mi.synth.outside` as files; its id is the case's name (every case's files
    are called mesh.obj and edit.json)."""

    name: str = ""

    @property
    def id(self) -> str:
        return self.name


def tasks_for(dim: str, folder: Path, limit: int | None, names: list[str] | None = None) -> list:
    """The cases of :mod:`apap_mi.synth.outside` written as mesh + edit files, as ``apap-mi deform`` reads them."""
    from apap_mi.synth import outside

    index = folder / "cases.json"
    # The files are rebuilt when the cases' code changed (a case added, an edit moved): its hash is the key.
    key = hashlib.sha256(Path(outside.__file__).read_bytes()).hexdigest()[:16]
    cases = json.loads(index.read_text()) if index.is_file() else None
    if not isinstance(cases, dict) or cases.get("built_by") != key:
        outside.write_cases(folder, dim)
        cases = {"cases": json.loads(index.read_text())["cases"], "built_by": key}
        index.write_text(json.dumps(cases, indent=2) + "\n")
    cases = cases["cases"]
    tasks = [OutsideTask(str(folder / c["mesh"]), str(folder / c["edit"]), c.get("object_name"), name=f"{dim}_{c['name']}")
             for c in cases if not names or c["name"] in names]
    return tasks[:limit] if limit else tasks


def silhouettes(mesh, dim: str, V: np.ndarray, resolution: int = 128) -> np.ndarray:
    """Coverage masks (views, R, R) of ``mesh`` with positions V from the optimisation's rig."""
    import torch

    from apap_mi.render import Renderer

    R = Renderer(mesh, views=dim, resolution=resolution, spp=1)
    with torch.no_grad():
        return np.stack([R(torch.as_tensor(V, dtype=torch.float32), view=v, seed=0, need_mask=True)[1].numpy() > 0.5
                         for v in range(R.num_views)])


def score(root: Path, task, methods: list[str], network) -> list[dict]:
    """Rows of one case: every method against the L_h-only result and the source."""
    from apap_mi.checks import bbox_diagonal
    from apap_mi.trust import silhouette_iou

    inst = common.load_instance(root / task.id)
    ref = common.load_result(root, task.id, REFERENCE)
    diag = bbox_diagonal(inst.source.V)
    source_feat = _features(network, root / task.id / "source")
    ref_masks = silhouettes(inst.source, inst.dim, ref) if ref is not None else None
    rows = []
    for key in methods:
        V = common.load_result(root, task.id, key)
        row = {"task": task.id, "key": key, "label": common.METHODS[key].label, "dim": inst.dim}
        if V is None:
            rows.append({**row, "status": "missing"})
            continue
        metrics = json.loads((root / task.id / key / "metrics.json").read_text())
        report_file = root / task.id / key / "report.json"
        trust = trust_region_of(report_file)
        feat = _features(network, root / task.id / key)
        row.update(status="ok", handle_error=metrics.get("handle_error"), wall_seconds=metrics.get("wall_seconds"),
                   similarity=float(np.mean(np.sum(feat * source_feat, axis=1))),
                   alpha=(trust or {}).get("alpha"))
        if ref is not None:
            row["iou_vs_lh"] = silhouette_iou(silhouettes(inst.source, inst.dim, V), ref_masks)
            row["max_move"] = float(np.linalg.norm(V - ref, axis=1).max() / diag)
        rows.append(row)
    return rows


def trust_region_of(report: Path) -> dict | None:
    """The trust region's record in a run's report.json (``apap_mi.trust.Safeguards``), or None."""
    if not report.is_file():
        return None
    return (json.loads(report.read_text()).get("safeguards") or {}).get("trust_region")


def _features(network, folder: Path) -> np.ndarray:
    """Unit-length EfficientNet-Lite0 features (views, 1280) of a run's canonical renders (giqa.npy)."""
    f = network.features(np.load(folder / "giqa.npy"))
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def unscaled(root: Path, task_id: str, key: str = "ours_no_skip") -> np.ndarray | None:
    """The SecondStage result before the trust region scaled it back, V_2 = V_1 + (V - V_1) / alpha.

    Exact where V_1 (the FirstStage result) is the L_h-only run's result: the same M iterations of
    Adam on L_h from the same J_0, with no random draw, so the two runs agree.
    """
    V, V1 = common.load_result(root, task_id, key), common.load_result(root, task_id, REFERENCE)
    report = root / task_id / key / "report.json"
    trust = trust_region_of(report)
    if V is None or V1 is None or not trust or "alpha" not in trust or trust["alpha"] <= 0:
        return None
    return V1 + (V - V1) / trust["alpha"]


def trust_method(methods: list[str]) -> str:
    """The first of ``methods`` that runs the SecondStage on unknown objects (``skip_unknown`` False), whose
    trust region the figure's last column undoes; ``ours_no_skip`` when none does."""
    return next((k for k in methods if ("skip_unknown", False) in common.METHODS[k].overrides), "ours_no_skip")


def figure(root: Path, tasks: list, methods: list[str], path: Path, resolution: int = 160) -> Path | None:
    """Per case: the source, each method, and Alg. 1's SecondStage as it was before the trust region."""
    cells, labels = [], []
    for t in tasks:
        if not (root / t.id / "case.npz").is_file():
            continue
        inst = common.load_instance(root / t.id)
        results = [common.load_result(root, t.id, k) for k in methods] + [unscaled(root, t.id, trust_method(methods))]
        cells.append(common.comparison_row(inst, results, resolution, with_target=False))
        labels.append(t.id.replace("_", "\n", 2))
    if not cells:
        return None
    cols = ["source"] + [common.METHODS[k].label for k in methods] + ["the SecondStage before the trust region"]
    return common.save_png(path, common.label_grid(cells, cols, labels))


def summary_rows(rows: list[dict], methods: list[str]) -> list[dict]:
    out = []
    for key in methods:
        mine = [r for r in rows if r["key"] == key and r.get("status") == "ok"]
        s = {"key": key, "label": common.METHODS[key].label, "n": len(mine)}
        for m in ("iou_vs_lh", "max_move", "similarity", "handle_error", "wall_seconds"):
            vals = [r[m] for r in mine if r.get(m) is not None]
            s[m] = float(np.mean(vals)) if vals else None
        s["kept"] = sum(1 for r in mine if r.get("iou_vs_lh") is not None and r["iou_vs_lh"] >= MIN_IOU)
        s["held_back"] = sum(1 for r in mine if r.get("alpha") is not None and r["alpha"] < 1.0)
        out.append(s)
    return out


def main(argv=None) -> int:
    args = parse(argv)
    from apap_mi.metrics.perceptual import EfficientNetLite0

    settings = common.settings_from_args(args, QUICK)
    root = args.runs / ("outside-" + settings.tag())
    limit = args.cases or (QUICK["cases"] if args.quick else None)
    tasks = {dim: tasks_for(dim, root / "cases" / dim, limit, args.names) for dim in args.dims}
    statuses = common.run_batch([t for ts in tasks.values() for t in ts], args.methods, settings, root,
                                backend=common.batch_backend(args), progress=args.progress)
    network = EfficientNetLite0()
    stem = common.output_stem(args.out, args.name, args.quick)
    sections, data, all_rows = [], {"settings": settings.describe(), "machine": common.machine(), "runs": str(root),
                                    "statuses": statuses, "dims": {}}, []
    sections.append(("", "Produced by `python experiments/outside_family.py " + " ".join(argv or sys.argv[1:]) + "`; "
                     + common.settings_text(settings.describe(), args.quick)))
    summary_columns = [Column("label", "method", "{}"), Column("n", "cases", "{}"),
                       Column("kept", f"IoU ≥ {MIN_IOU}", "{}"), Column("iou_vs_lh", "mean IoU vs L_h only", "{:.3f}"),
                       Column("max_move", "mean max move", "{:.3f}"), Column("similarity", "mean EffNet sim.", "{:.3f}"),
                       Column("held_back", "held back", "{}"), Column("wall_seconds", "mean s", "{:.0f}")]
    for dim, dim_tasks in tasks.items():
        rows = [r for t in dim_tasks if (root / t.id / "case.npz").is_file() for r in score(root, t, args.methods, network)]
        all_rows += rows
        picture = figure(root, dim_tasks, args.methods, stem.with_name(f"{stem.name}_{dim}.png"))
        data["dims"][dim] = {"rows": rows, "summary": summary_rows(rows, args.methods)}
        sections.append((f"{dim.upper()}: summary over {len(dim_tasks)} cases",
                         common.markdown_table(data["dims"][dim]["summary"], summary_columns)
                         + (f"\n\n![{dim}]({picture.name})" if picture else "")))
        sections.append((f"{dim.upper()}: per case", common.markdown_table(rows, COLUMNS)))
    written = common.write_report(stem, "Meshes outside the embedded prior's families", sections, data, all_rows, COLUMNS)
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
