"""`apap-mi render MESH [--scene TEMPLATE] [--views N] [--spp N] --out FILE`: pictures from a scene template.

The views are laid side by side (a turntable strip with ``--views``). ``.exr`` files hold linear
radiance (OpenEXR, float32); ``.png`` files are clipped to [0, 1] and sRGB-encoded.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from apap_mi.errors import UserError

OUTPUT_FORMATS = (".png", ".exr")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("render", help="render a mesh with a Mitsuba scene template (PNG or EXR)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mesh", type=Path, help="mesh file (OBJ/PLY/OFF/GLB); normalised to the unit cube")
    p.add_argument("--scene", default=None,
                   help="template path or name in scenes/ (2d, 3d_four_view, pbr_compare); "
                        "default: 2d for a planar mesh, else 3d_four_view (unlit, as the prior sees it: "
                        "a mesh without texture shows as a flat silhouette; pbr_compare shades it)")
    p.add_argument("--views", type=int, default=None,
                   help="turntable of N views about the y axis from the template's first camera "
                        "(default: every camera of the template)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the template's)")
    p.add_argument("--resolution", type=int, default=None, help="image side in pixels (default: the template's)")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (e.g. cuda_ad_rgb on a GPU)")
    p.add_argument("--out", type=Path, action="append", required=True,
                   help="output image, .png (sRGB) or .exr (linear); repeat for several formats")
    p.set_defaults(func=run)


def linear_to_srgb8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear radiance -> uint8 sRGB (clipped to [0, 1] first)."""
    from apap_mi.render.srgb import linear_to_srgb

    return (linear_to_srgb(image) * 255.0 + 0.5).astype(np.uint8)


def write_image(image: np.ndarray, path: Path) -> Path:
    """Write linear radiance (H, W, 3) as EXR (as is) or PNG (sRGB), by the file's extension."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"RGB": np.ascontiguousarray(image, dtype=np.float32)}) as f:
            f.write(str(path))
    elif suffix == ".png":
        from PIL import Image

        Image.fromarray(linear_to_srgb8(image)).save(path)
    else:
        raise ValueError(f"{path}: unsupported image format '{suffix}'; use one of {OUTPUT_FORMATS}")
    return path


def run(args: argparse.Namespace) -> int:
    from apap_mi.geometry.mesh import load_mesh
    from apap_mi.render.scenes import load_scene, render_template_views, template_path

    for out in args.out:
        if out.suffix.lower() not in OUTPUT_FORMATS:
            raise UserError(f"--out {out}: use a .png or .exr file name")
    if args.views is not None and args.views < 1:
        raise UserError("--views must be at least 1")
    mesh = load_mesh(args.mesh)
    template = template_path(args.scene or ("2d" if mesh.is_planar else "3d_four_view"))
    params = {}
    if args.spp is not None:
        params["spp"] = args.spp
    if args.resolution is not None:
        params["width"] = params["height"] = args.resolution
    scene = load_scene(template, mesh=mesh, variant=args.variant, **params)
    images = render_template_views(scene, views=args.views, seed=args.seed)
    strip = np.concatenate(images, axis=1)
    for out in args.out:
        print(f"wrote {write_image(strip, out)} ({strip.shape[1]}x{strip.shape[0]}, {len(images)} views, {template.name})")
    return 0
