"""`apap-mi arap`: the ARAP baseline on the same inputs, with the same output files."""

from __future__ import annotations

import argparse

from apap_mi.commands._common import add_mesh_and_edit, load_inputs


def add_parser(sub) -> None:
    p = sub.add_parser("arap", help="ARAP baseline (libigl) on a mesh and edit", description=__doc__)
    add_mesh_and_edit(p)
    p.add_argument("--resolution", type=int, default=256, help="resolution of summary.png")
    p.add_argument("--max-iter", type=int, default=10, help="ARAP local-global iterations (libigl default 10)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from apap_mi.baselines import run_arap_to_folder

    mesh, edit = load_inputs(args)
    _, report = run_arap_to_folder(mesh, edit, args.out, resolution=args.resolution, max_iter=args.max_iter)
    print(f"[apap-mi] ARAP handle error {report['handle_error_before']:.4f} -> {report['handle_error_after']:.4f}; wrote {args.out}")
    return 0
