"""Complex 3D deformations (supplementary, "Complex 3D Deformation Examples"): handle rotations carried
to the Jacobians by geodesic weights, against ARAP and translation-only handles.

Four edits of the articulated APAP-Synth family (``quadruped``, one sample), each with its intended
pose build(θ'):

    leg       the front leg swung 0.6 rad forward about its hip (an articulation)
    tail      the tail curled up by 90° (a bend of a long part)
    neck      the head turned 0.8 rad about the neck's axis, the turn fading over the neck (a twist)
    leg+tail  both at once (two handles, each with its own rotation)

Every method meets the same point constraints (the handles' targets; the standing feet as anchors):
ARAP; Alg. 1 with translation-only handles (``init='lh'``); Alg. 1 with the handles' rotations
(``init='transforms'``: L_h from the turned Jacobians; ``init='transforms_poisson'``: the 'poisson'
solve from them). Each Alg. 1 method runs with the embedded prior (APAP) and without (prior 'none',
L_h only), which separates the prior's part. Pictures: ``scenes/pbr_compare.xml`` path traced (as
``fig3d_compare.py``), handles red, anchors green, the edit as a grey arrow.

    python experiments/complex_deform.py              # the tiny prior's preset schedule (N = 1000, LoRA 200)
    python experiments/complex_deform.py --quick      # N = 200, LoRA 40, smaller pictures
    python experiments/complex_deform.py --from-json experiments/results/complex_deform.json

Runs are kept in ``--runs``/complex_deform/<settings>/<case>/<method>/ (``result.npz``: a finished
run, skipped when the script is run again). Writes ``complex_deform.{md,json,png}`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

CATEGORY, SEED = "quadruped", 26
"""The sample: standing square (front leg straight, head not turned, tail little curled)."""
CASES = {"leg": ["leg_forward"], "tail": ["tail_up"], "neck": ["head_left"], "leg+tail": ["leg_forward", "tail_up"]}
"""Case -> the family's edits it applies at once."""


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    short: str
    """Column name in the figure."""
    init: str | None = None
    """DeformConfig.init; None: ARAP."""
    prior: bool = True
    """With the settings' prior (APAP) or without (L_h only)."""

    @property
    def rotations(self) -> bool:
        return self.init in ("transforms", "transforms_poisson")


METHODS = [
    Method("arap", "ARAP", "ARAP"),
    Method("lh", "L_h only, translation", "L_h transl.", "lh", prior=False),
    Method("lh_transforms", "L_h only, transforms", "L_h transf.", "transforms", prior=False),
    Method("transforms_poisson_only", "transforms + Poisson (no prior)", "transf.+Poisson", "transforms_poisson", prior=False),
    Method("apap", "APAP, translation", "APAP transl.", "lh"),
    Method("apap_transforms", "APAP, transforms", "APAP transf.", "transforms"),
    Method("apap_transforms_poisson", "APAP, transforms + Poisson", "APAP tr.+Poisson", "transforms_poisson"),
]
PICTURED = ["arap", "apap", "apap_transforms", "apap_transforms_poisson"]
QUICK = {"iters_first": 300, "iters_second": 100, "lora_steps": 40, "size": 192, "render_spp": 16}
FULL = {"size": 256, "render_spp": 64}
VIEWS = (-27.0, 63.0)
"""Yaw (degrees about +y) of the pictured views from the template's camera: the side (camera on +z), the front (+x)."""
CAMERA_DISTANCE = 0.8
"""The template camera's distance, scaled: the quadruped fills more of the picture."""


def build_cases(names: list[str]) -> dict:
    """{case: SynthEdit} of the sample (the single edits share one build of the source)."""
    from apap_mi.synth import make_combined_edit, make_edits

    singles = sorted({CASES[c][0] for c in names if len(CASES[c]) == 1})
    built = {e.edit_name: e for e in make_edits(CATEGORY, SEED, singles)}
    return {c: built[CASES[c][0]] if len(CASES[c]) == 1 else make_combined_edit(CATEGORY, SEED, CASES[c]) for c in names}


def run_method(case, method: Method, settings, folder: Path, lora_from: Path | None) -> dict:
    """Run one method on one case into ``folder`` (``result.npz`` + ``row.json``); a finished one is read back."""
    import json

    from apap_mi.metrics import edit_metrics

    done = folder / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    edit = case.to_edit() if method.rotations else case.without_rotations().to_edit()
    t0 = time.perf_counter()
    if method.init is None:
        from apap_mi.baselines import run_arap_to_folder

        V = run_arap_to_folder(case.source, edit, folder, resolution=128)[0].V
    else:
        from apap_mi.deform import deform

        config = dataclasses.replace(settings.deform_config(common.Method(method.key, method.label)), init=method.init,
                                     **({} if method.prior else {"prior": "none"}))
        if lora_from is not None and (lora_from / "apap_mi_cache.json").is_file() and not (folder / "lora").exists():
            shutil.copytree(lora_from, folder / "lora")  # the same source: the instance adaptation is shared
        V = deform(case.source, edit, config, out_dir=folder, progress=False).mesh.V
    seconds = time.perf_counter() - t0
    np.savez_compressed(folder / "result.npz", V=V)
    row = {"label": method.label, "key": method.key, "status": "ok", "wall_seconds": seconds,
           **edit_metrics(case.source, V, case.to_edit(), case.target)}
    done.write_text(json.dumps(row, indent=2) + "\n")
    return row


def render_case(case, results: dict, size: int, spp: int) -> list[list[np.ndarray]]:
    """Rows of pictures (one per view): source, intended shape, then each pictured method."""
    from apap_mi.render import annotate
    from experiments.fig3d_compare import TEMPLATE_CAMERA, LookAtCamera, render_pbr, yawed

    origin = tuple(CAMERA_DISTANCE * c for c in TEMPLATE_CAMERA)
    cams = [LookAtCamera(yawed(origin, yaw), (0, 0, 0), size) for yaw in VIEWS]
    e = case.to_edit()
    columns = [("source", case.source, case.source.V), ("intended", case.target, None)]
    columns += [(k, case.source, results.get(k)) for k in PICTURED]
    rows = [[] for _ in cams]
    for name, mesh, V in columns:
        if name == "intended":
            pictures = render_pbr(mesh, cams, spp)
        elif V is None:
            pictures = [np.full((size, size, 3), 0.85, np.float32)] * len(cams)
        else:
            imgs = render_pbr(mesh.with_vertices(V), cams, spp)
            pictures = [annotate(img, cam, 0, V[e.handle_ids], e.handle_targets, V[e.anchor_ids])
                        for img, cam in zip(imgs, cams)]
        for row, picture in zip(rows, pictures):
            row.append(picture)
    return rows


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES), help="which edits (default: all)")
    p.add_argument("--size", type=int, help=f"pixels per picture (default {FULL['size']}; --quick {QUICK['size']})")
    p.add_argument("--render-spp", type=int, help=f"path-tracing samples per pixel (default {FULL['render_spp']})")
    p.add_argument("--out", type=Path, default=common.RESULTS, help="where the figure and table go")
    common.add_settings_arguments(p, QUICK)
    common.add_from_json_argument(p)
    return p.parse_args(argv)


COLUMNS = [Column("case", "case", "{}"), Column("label", "method", "{}"), Column("chamfer_to_intended", "Chamfer to intended ↓"),
           Column("handle_error", "handle err. ↓"), Column("wall_seconds", "s", "{:.0f}")]


def run(args) -> tuple[dict, Path, Path | None]:
    from apap_mi.metrics import edit_metrics

    settings = common.settings_from_args(args, QUICK)
    pick = lambda name: getattr(args, name) if getattr(args, name) is not None else (QUICK if args.quick else FULL)[name]  # noqa: E731
    root = args.runs / "complex_deform" / settings.tag()
    t0 = time.perf_counter()
    cases = build_cases(args.cases)
    build_seconds = time.perf_counter() - t0
    rows, cells, row_labels = [], [], []
    lora_from = None
    for name, case in cases.items():
        rows.append({"case": name, "label": "source", "key": "source", "status": "ok",
                     **edit_metrics(case.source, case.source.V, case.to_edit(), case.target)})
        results = {}
        for m in METHODS:
            folder = root / name / m.key
            row = run_method(case, m, settings, folder, lora_from)
            rows.append({"case": name, **row})
            results[m.key] = np.load(folder / "result.npz")["V"]
            if m.init is not None and m.prior and (folder / "lora").is_dir():
                lora_from = folder / "lora"
            print(f"[complex_deform] {name:9s} {m.label:34s} Chamfer {row['chamfer_to_intended']:.5f}  "
                  f"handle err. {row['handle_error']:.5f}  {row['wall_seconds']:.0f} s", flush=True)
        for v, picture_row in enumerate(render_case(case, results, pick("size"), pick("render_spp"))):
            cells.append(picture_row)
            row_labels.append(f"{name}\n{case.edit_name}\nview {v + 1}")
    stem = common.output_stem(args.out, "complex_deform", args.quick)
    labels = {m.key: m.short for m in METHODS}
    figure = common.save_png(stem.with_suffix(".png"), common.label_grid(
        cells, ["Source", "Intended"] + [labels[k] for k in PICTURED], row_labels))
    data = {"rows": rows, "settings": settings.describe(), "quick": args.quick, "size": pick("size"),
            "render_spp": pick("render_spp"), "category": CATEGORY, "seed": SEED, "cases": {c: CASES[c] for c in cases},
            "case_vertices": {c: len(e.source.V) for c, e in cases.items()}, "build_seconds": build_seconds,
            "machine": common.machine(), "runs": str(root)}
    return data, stem, figure


def report(data: dict, figure: Path | None) -> list[tuple[str, str]]:
    rows = [r for r in data["rows"] if r.get("status") == "ok"]
    notes = "\n".join([
        f"- Sample: `{data['category']}` seed {data['seed']} ({next(iter(data['case_vertices'].values()))} vertices); "
        f"edits: " + "; ".join(f"{c} = {' + '.join(v)}" for c, v in data["cases"].items()) + ".",
        f"- Settings: {common.settings_text(data['settings'], data['quick'])}; 'L_h only' rows: the same with prior "
        "'none' (FirstStage alone).",
        "- Chamfer: symmetric, to build(θ') in the source's normalised units (`apap_mi.metrics.edit_metrics`); "
        "'source' is the unedited mesh.",
        f"- Pictures: `scenes/pbr_compare.xml`, {data['size']} px, {data['render_spp']} spp; the template's camera "
        f"{CAMERA_DISTANCE:g}x as far, turned about +y to the side (view 1, {VIEWS[0]:g}°) and the front (view 2, "
        f"{VIEWS[1]:g}°).",
    ])
    return [("", f"![complex deformations]({figure.name})" if figure else "no figure"),
            ("Results", common.markdown_table(rows, COLUMNS)), ("Notes", notes)]


def main(argv=None) -> int:
    args = parse(argv)
    data, stem, figure = common.stored_or_run(args, run)
    sections = report(data, figure)
    written = common.write_report(stem, "Complex 3D deformations: handle rotations vs ARAP and translation-only handles",
                                  sections, data)
    print(common.markdown_table([r for r in data["rows"] if r.get("status") == "ok"], COLUMNS))
    common.print_written(written, figure, args.from_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
