"""`apap-mi synth --out DIR`: APAP-Synth objects and edits with known answers, in the APAP-Bench layout.

For each category and each of N samples (seeds S, S+1, ...), one object folder per dimension::

    DIR/<category>_<seed>/mesh.obj            3D (vertex colours), normalised units
    DIR/<category>_<seed>_2d/mesh.obj         2D side view in z = 0 (+ mesh.mtl, mesh_texture.png)
    <object>/metadata.json                    object_name, category, seed, dim, theta, and per edit theta'
    <object>/keypoints/<edit>/user_single_keypoints.txt        handle "index x y z" (index and target)
    <object>/keypoints/<edit>/constraint_single_keypoints.txt  anchor "index x y z"
    <object>/keypoints/<edit>/edit.json       the same edit by position (handles, anchors, region_radius)
    <object>/keypoints/<edit>/target.obj      the intended shape build(theta') in the SOURCE's frame
                                              (load it with normalise=False: renormalising rescales it)

Every edit of a sample that shows in the view is written (2D skips those along the view direction).
With ``--manifest``, ``DIR/manifest.jsonl`` lists one ``apap-mi batch`` run per (edit, method) of every
object in DIR (keypoint files, paths relative to DIR).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from apap_mi.errors import UserError


def add_parser(subparsers) -> None:
    from apap_mi.batch.manifest import METHODS
    from apap_mi.synth import ARTICULATED_CATEGORIES, CATEGORIES

    p = subparsers.add_parser(
        "synth",
        help="procedural objects with edits whose plausible answer is known (APAP-Bench layout)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--categories", nargs="+", default=list(CATEGORIES), metavar="NAME",
                   help=f"categories to build (default: all of {' '.join(CATEGORIES)}; also the articulated "
                        f"{' '.join(ARTICULATED_CATEGORIES)})")
    p.add_argument("--per-category", type=int, default=2, metavar="N", help="samples per category (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first sample; sample k uses seed + k (default 0)")
    p.add_argument("--dim", choices=("2d", "3d", "both"), default="both", help="which versions to write (default both)")
    p.add_argument("--manifest", action="store_true",
                   help="also write DIR/manifest.jsonl: one `apap-mi batch` run per (edit, method) of every object in DIR")
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS), metavar="METHOD",
                   help=f"methods of the manifest's runs, of {' '.join(METHODS)} (default: all)")
    p.set_defaults(func=run)


MANIFEST_FILE = "manifest.jsonl"


def _write_object(edits, folder: Path) -> dict:
    from apap_mi.edit import write_edit_json, write_keypoints
    from apap_mi.geometry import save_obj
    from apap_mi.synth import as_dict

    first = edits[0]
    save_obj(first.source, folder / "mesh.obj")
    meta = {
        "object_name": first.source.object_name,
        "category": first.category,
        "seed": int(first.seed),
        "dim": first.dim,
        "units": "normalised (unit cube); target.obj shares the source's frame",
        "theta": as_dict(first.params),
        "edits": {},
    }
    for e in edits:
        d = folder / "keypoints" / e.edit_name
        edit = e.to_edit().validate(len(e.source.V))
        write_keypoints(edit, e.source, d)
        write_edit_json(edit, e.source, d / "edit.json")
        save_obj(e.target, d / "target.obj")
        entry = e.metadata()
        (d / "metadata.json").write_text(json.dumps(entry, indent=2) + "\n")
        meta["edits"][e.edit_name] = {"theta_edited": entry["theta_edited"], "moving_parts": entry["moving_parts"]}
    (folder / "metadata.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from apap_mi.progress import progress_bar

    from apap_mi.synth import ARTICULATED_CATEGORIES, CATEGORIES, make_edits

    unknown = [c for c in args.categories if c not in CATEGORIES + ARTICULATED_CATEGORIES]
    if unknown:
        raise UserError(f"unknown categories {unknown}; choose from {' '.join(CATEGORIES + ARTICULATED_CATEGORIES)}")
    if args.per_category < 1:
        raise UserError("--per-category must be at least 1")
    dims = ("3d", "2d") if args.dim == "both" else (args.dim,)
    jobs = [(c, args.seed + k, d) for c in args.categories for k in range(args.per_category) for d in dims]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    n_objects = n_edits = 0
    for category, seed, dim in progress_bar(jobs, desc="apap-mi synth", unit="object"):
        edits = make_edits(category, seed, dim=dim)
        if not edits:
            tqdm.write(f"[apap-mi] {category} seed {seed}: no edit shows in {dim}; skipped")
            continue
        folder = args.out / (f"{category}_{seed:04d}" + ("_2d" if dim == "2d" else ""))
        _write_object(edits, folder)
        n_objects += 1
        n_edits += len(edits)
    print(f"[apap-mi] wrote {n_objects} objects, {n_edits} edits to {args.out} in {time.perf_counter() - t0:.1f} s")
    if args.manifest:
        from apap_mi.batch import write_manifest
        from apap_mi.bench import load_bench, manifest_runs

        runs = manifest_runs(load_bench(args.out), args.methods)
        path = write_manifest(args.out / MANIFEST_FILE, runs)
        print(f"[apap-mi] wrote {path} ({len(runs)} runs); run them with: apap-mi batch {path} --out RUNS_DIR")
    return 0
