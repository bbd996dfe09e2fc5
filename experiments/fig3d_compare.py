"""3D comparisons as the paper's Fig. 3: source / ARAP / APAP from two views plus a zoom.

Each row is one edit; columns are View 1 (source, ARAP, Ours), View 2 (source, ARAP, Ours) and View 2
zoomed in on the edit (source, ARAP, Ours), path traced with the physically based template
``scenes/pbr_compare.xml`` (rough plastic with the mesh's colours, ground plane, area light).
Markers as the paper's: handle red, anchor green, the edit as a grey arrow (drawn on top).

    python experiments/fig3d_compare.py                       # 4 APAP-Synth 3D edits, embedded prior
    python experiments/fig3d_compare.py --quick               # 1 edit, reduced iterations and renders
    python experiments/fig3d_compare.py --mesh M.obj --edit E.json [--mesh M2.obj --edit E2.json ...]
    python experiments/fig3d_compare.py --from-json experiments/results/fig3d_compare.json   # the table again

Runs are shared with ``synth_plausibility.py`` when the settings match. Writes ``fig3d_compare.png``
and ``fig3d_compare.{md,json}`` (handle error, Chamfer to the intended shape and distance to the family
of the shown edits) into ``--out``, and user-study folders (ARAP vs Ours) beside the runs.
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
from experiments.common import Column  # noqa: E402

METHOD_KEYS = ["arap", "ours"]
QUICK = {"edits": 1, "iters_first": 60, "iters_second": 40, "lora_steps": 10,
         "family_candidates": 6, "family_evals": 15, "size": 128, "render_spp": 16}
FULL = {"edits": 4, "size": 320, "render_spp": 64}
TEMPLATE_CAMERA = (0.9, 0.65, 1.75)
"""View 1: the template's camera (front-right, above)."""
TEMPLATE_FOV = 40.0
"""The template's horizontal field of view (degrees)."""


class LookAtCamera:
    """A pinhole looking from ``origin`` at ``target`` (+y up): what :func:`apap_mi.render.annotate` projects with."""

    def __init__(self, origin, target, resolution: int, fov_x_deg: float = TEMPLATE_FOV):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.target = np.asarray(target, dtype=np.float64)
        self.resolution = int(resolution)
        self.fov_x_deg = fov_x_deg

    def project(self, points: np.ndarray, view: int = 0) -> np.ndarray:
        """(N, 2) pixels (x right, y down) of world points (N, 3); NaN behind the camera."""
        from apap_mi.render.cameras import camera_frame

        R = camera_frame(self.origin, self.target)
        q = (np.atleast_2d(points) - self.origin) @ R.T
        t = math.tan(math.radians(self.fov_x_deg) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = q[:, 0] / (q[:, 2] * t), q[:, 1] / (q[:, 2] * t)
        px = np.stack([(x + 1) * 0.5 * self.resolution, (1 - y) * 0.5 * self.resolution], axis=1)
        px[q[:, 2] <= 0] = np.nan
        return px


def yawed(origin, degrees: float) -> tuple[float, float, float]:
    """``origin`` turned about +y by ``degrees`` (as the turntable of ``apap-mi render``)."""
    a = math.radians(degrees)
    x, y, z = origin
    return (math.cos(a) * x + math.sin(a) * z, y, -math.sin(a) * x + math.cos(a) * z)


def cameras_for(inst, size: int, yaw2: float, zoom: float) -> list[LookAtCamera]:
    """View 1, View 2, and View 2 moved towards the edit (midpoint of the handle and its target) by ``zoom``."""
    e = inst.edit
    focus = 0.5 * (inst.source.V[e.handle_ids].mean(axis=0) + e.handle_targets.mean(axis=0))
    o2 = np.asarray(yawed(TEMPLATE_CAMERA, yaw2))
    zoom_origin = focus + (o2 - focus) / zoom
    return [LookAtCamera(TEMPLATE_CAMERA, (0, 0, 0), size), LookAtCamera(o2, (0, 0, 0), size),
            LookAtCamera(zoom_origin, focus, size)]


def render_pbr(mesh, cams: list[LookAtCamera], spp: int, seed: int = 0) -> list[np.ndarray]:
    """sRGB pictures (H, W, 3) of ``mesh`` from each camera with the physically based template."""
    import mitsuba as mi
    import torch

    from apap_mi.render import load_scene
    from apap_mi.render.renderer import linear_to_srgb

    size = cams[0].resolution
    scene = load_scene("pbr_compare", mesh=mesh, spp=spp, width=size, height=size, fov=TEMPLATE_FOV)
    params = mi.traverse(scene)
    out = []
    for cam in cams:
        params["camera.to_world"] = mi.Transform4f().look_at(origin=[float(v) for v in cam.origin],
                                                            target=[float(v) for v in cam.target], up=[0, 1, 0])
        params.update()
        img = torch.from_numpy(np.array(mi.render(scene, sensor=0, seed=seed, spp=spp), dtype=np.float32))
        out.append(np.clip(linear_to_srgb(img).numpy(), 0.0, 1.0))
    return out


def figure_row(inst, results: dict[str, np.ndarray], size: int, spp: int, yaw2: float, zoom: float) -> list[np.ndarray]:
    """[V1 source, V1 ARAP, V1 Ours, V2 source, V2 ARAP, V2 Ours, zoom source, zoom ARAP, zoom Ours]."""
    from apap_mi.render import annotate

    cams = cameras_for(inst, size, yaw2, zoom)
    e = inst.edit
    columns = [("source", inst.source.V)] + [(k, results.get(k)) for k in METHOD_KEYS]
    pictures = {}
    for name, V in columns:
        if V is None:
            pictures[name] = [np.full((size, size, 3), 0.85, np.float32)] * len(cams)
            continue
        imgs = render_pbr(inst.source.with_vertices(V), cams, spp)
        pictures[name] = [annotate(img, cam, 0, V[e.handle_ids], e.handle_targets, V[e.anchor_ids])
                          for img, cam in zip(imgs, cams)]
    return [pictures[name][v] for v in range(len(cams)) for name, _ in columns]


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--edits", type=int, help=f"APAP-Synth 3D edits (default {FULL['edits']}; --quick {QUICK['edits']})")
    p.add_argument("--categories", nargs="+", help="APAP-Synth categories (default: all)")
    p.add_argument("--mesh", type=Path, action="append", help="a mesh of your own (repeat with one --edit each)")
    p.add_argument("--edit", type=Path, action="append", help="its edit JSON (handles/anchors by position)")
    p.add_argument("--object", dest="object_name", help="object name of --mesh for the prior")
    p.add_argument("--size", type=int, help=f"pixels per picture (default {FULL['size']}; --quick {QUICK['size']})")
    p.add_argument("--render-spp", type=int, help=f"path-tracing samples per pixel (default {FULL['render_spp']})")
    p.add_argument("--yaw2", type=float, default=-110.0, help="View 2: View 1 turned about +y by this (degrees)")
    p.add_argument("--zoom", type=float, default=1.8, help="zoom factor of the third picture (default 1.8)")
    p.add_argument("--out", type=Path, default=common.RESULTS, help="where the figure and table go")
    common.add_settings_arguments(p, QUICK)
    common.add_from_json_argument(p)
    return p.parse_args(argv)


COLUMNS = [Column("task", "edit", "{}"), Column("label", "method", "{}"), Column("handle_error", "handle err. ↓"),
           Column("chamfer_to_intended", "Chamfer to intended ↓"), Column("family_distance", "dist. to family ↓"),
           Column("wall_seconds", "s", "{:.0f}")]


def run(args) -> tuple[dict, Path, Path | None]:
    """Run (or resume) the batch, path trace the figure, write the user-study folders: (data, stem, figure)."""
    settings = common.settings_from_args(args, QUICK)
    pick = lambda name: getattr(args, name) if getattr(args, name) is not None else (QUICK if args.quick else FULL)[name]  # noqa: E731
    if args.mesh or args.edit:
        if not args.mesh or not args.edit or len(args.mesh) != len(args.edit):
            raise SystemExit("error: give one --edit per --mesh")
        tasks = [common.FileTask(str(m), str(e), args.object_name) for m, e in zip(args.mesh, args.edit)]
    else:
        tasks = common.synth_tasks("3d", pick("edits"), args.categories)
    root = args.runs / settings.tag()
    statuses = common.run_batch(tasks, METHOD_KEYS, settings, root, backend=common.batch_backend(args),
                                progress=args.progress)

    size, spp = pick("size"), pick("render_spp")
    cells, labels = [], []
    for t in tasks:
        if not (root / t.id / "case.npz").is_file():
            continue
        inst = common.load_instance(root / t.id)
        results = {k: common.load_result(root, t.id, k) for k in METHOD_KEYS}
        cells.append(figure_row(inst, results, size, spp, args.yaw2, args.zoom))
        labels.append(t.id.replace("_", "\n", 2))
    figure = None
    stem = common.output_stem(args.out, "fig3d_compare", args.quick)
    if cells:
        names = ["Source", "ARAP", "Ours"]
        cols = [f"{v}: {n}" for v in ("View 1", "View 2", "View 2 (zoom)") for n in names]
        figure = common.save_png(stem.with_suffix(".png"), common.label_grid(cells, cols, labels))
    common.write_study_items(root, tasks, root / "study_3d")
    rows = common.load_rows(root, tasks, ["source", *METHOD_KEYS])
    data = {"rows": rows, "settings": settings.describe(), "quick": args.quick, "size": size, "render_spp": spp,
            "yaw2": args.yaw2, "zoom": args.zoom, "machine": common.machine(), "runs": str(root), "statuses": statuses,
            "second_stage_iterations": second_stage_iterations(root, tasks)}
    return data, stem, figure


def second_stage_iterations(root: Path, tasks) -> dict[str, int]:
    """{edit: SecondStage iterations that Ours ran} from its runs' report.json (0 where a safeguard or the
    preset skipped the stage, so the column shows the L_h result)."""
    counts = {}
    for t in tasks:
        path = common.method_dir(root, t.id, "ours") / "report.json"
        if path.is_file():
            counts[t.id] = int(json.loads(path.read_text())["iterations"]["second"])
    return counts


def second_stage_note(counts: dict[str, int] | None) -> list[str]:
    """A line saying on which shown edits Ours ran no SecondStage (none for a JSON without the counts)."""
    if not counts:
        return []
    skipped = [task for task, n in counts.items() if n == 0]
    if not skipped:
        return [f"- Ours ran its SecondStage on all {len(counts)} edits."]
    return [f"- Ours ran no SecondStage on {len(skipped)} of {len(counts)} edits ({', '.join(skipped)}): there its column "
            "is the L_h result (the embedded preset's 3D row skips the SecondStage, `experiments/results/validation_3d.md`; "
            "`--no-skip-second-stage` runs it)."]


def report(data: dict, figure: Path | None) -> tuple[list[tuple[str, str]], list[dict]]:
    """(sections of the Markdown, the rows of the table) of a batch's results ``data``."""
    rows = data["rows"]
    per_edit = [r for r in rows if r.get("status") == "ok"]
    notes = "\n".join([
        f"- Settings: {common.settings_text(data['settings'], data['quick'])}.",
        f"- Pictures: `scenes/pbr_compare.xml`, {data['size']} px, {data['render_spp']} spp path tracing; View 2 = View 1 "
        f"turned by {data['yaw2']:g}° about +y; zoom = View 2 moved {data['zoom']:g}× closer to the midpoint of handle "
        "and target.",
        f"- User-study folders (3D, ARAP vs Ours): `{Path(data['runs']) / 'study_3d'}` ({common.finished_pairs(rows)} edits).",
        *second_stage_note(data.get("second_stage_iterations")),
    ])
    sections = [("", f"![3D comparison]({figure.name})" if figure else "no finished edit to show"),
                ("Edits shown", common.markdown_table(per_edit, COLUMNS)), ("Notes", notes)]
    return sections, per_edit


def main(argv=None) -> int:
    args = parse(argv)
    data, stem, figure = common.stored_or_run(args, run)
    sections, per_edit = report(data, figure)
    written = common.write_report(stem, "Fig. 3: 3D shape deformation, ARAP vs Ours", sections, data)
    print(common.markdown_table(per_edit, COLUMNS))
    common.print_written(written, figure, args.from_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
