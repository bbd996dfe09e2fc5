"""`apap-mi mesh2d IMAGE --out DIR`: a textured 2D mesh in the APAP-Bench layout, with suggested edits.

DIR/mesh.obj (+ mesh.mtl, mesh_texture.png) in normalised units, DIR/metadata.json with ``object_name``,
DIR/mask.png (the cleaned foreground), and with ``--suggest-edits K`` for each edit ``<id>``:
DIR/keypoints/<id>/user_single_keypoints.txt + constraint_single_keypoints.txt (official form) and
DIR/edits/<id>.json (handles/anchors/region_radius form).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from apap_mi.errors import UserError


def add_parser(subparsers) -> None:
    from apap_mi.mesh2d import EditSuggestionConfig, Mesh2DConfig

    m, e = Mesh2DConfig(), EditSuggestionConfig()
    p = subparsers.add_parser(
        "mesh2d",
        help="image of an object -> textured 2D mesh (APAP-Bench 2D layout), optionally with suggested edits",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("image", type=Path, help="PNG/JPEG; alpha channel or a near-white background gives the mask")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--object", dest="object_name", default=None, help="what the image shows (prompt text); default: the file name")
    p.add_argument("--mask", type=Path, default=None, help="foreground mask image of the same size (white = object)")
    p.add_argument("--vertices", type=int, default=m.n_vertices, help=f"target vertex count (default {m.n_vertices})")
    p.add_argument("--min-angle", type=float, default=m.min_angle, help=f"minimum triangle angle, degrees (default {m.min_angle:g})")
    p.add_argument("--white-threshold", type=float, default=m.white_threshold,
                   help=f"background = all channels above this, without alpha (default {m.white_threshold:g})")
    p.add_argument("--keep-holes", action="store_true",
                   help="keep holes of the mask as holes of the mesh (default: fill them, as APAP-Bench)")
    p.add_argument("--suggest-edits", type=int, default=0, metavar="K", help="write K benchmark-style edits (default 0)")
    p.add_argument("--magnitude", type=float, nargs=2, default=list(e.magnitude), metavar=("MIN", "MAX"),
                   help=f"handle displacement range, normalised units (default {e.magnitude[0]:g} {e.magnitude[1]:g})")
    p.add_argument("--region-radius", type=float, default=e.region_radius, help=f"region handle/anchor radius (default {e.region_radius:g})")
    p.add_argument("--seed", type=int, default=e.seed, help="seed of the edit suggestion (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from PIL import Image

    from apap_mi.edit import write_edit_json, write_keypoints
    from apap_mi.geometry import Normalization, save_obj
    from apap_mi.mesh2d import EditSuggestionConfig, Mesh2DConfig, image_to_mesh, suggest_edits

    if args.suggest_edits < 0:
        raise UserError("--suggest-edits must be 0 or more")
    lo, hi = args.magnitude
    if not 0 < lo <= hi:
        raise UserError(f"--magnitude needs 0 < MIN <= MAX, got {lo:g} {hi:g}")
    config = Mesh2DConfig(n_vertices=args.vertices, min_angle=args.min_angle, white_threshold=args.white_threshold,
                          keep_holes=args.keep_holes)
    mesh, mask = image_to_mesh(args.image, args.mask, config, object_name=args.object_name)
    # The file is written in normalised units, as APAP-Bench's meshes; edits are then in the same units.
    mesh = dataclasses.replace(mesh, normalization=Normalization.identity())

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    save_obj(mesh, out / "mesh.obj")
    (out / "metadata.json").write_text(json.dumps({"object_name": mesh.object_name}, indent=2) + "\n")
    Image.fromarray(mask.astype(np.uint8) * 255).save(out / "mask.png")
    print(f"{out / 'mesh.obj'}: {len(mesh.V)} vertices, {len(mesh.F)} triangles ({'; '.join(mesh.log)})")

    if args.suggest_edits:
        ecfg = EditSuggestionConfig(magnitude=(lo, hi), region_radius=args.region_radius, seed=args.seed)
        for i, edit in enumerate(suggest_edits(mesh, args.suggest_edits, ecfg)):
            eid = f"{i:04d}"
            write_keypoints(edit, mesh, out / "keypoints" / eid)
            write_edit_json(edit, mesh, out / "edits" / f"{eid}.json")
        print(f"{args.suggest_edits} edits in {out / 'keypoints'} and {out / 'edits'}")
    return 0
