"""Mitsuba XML scene templates (``scenes/*.xml``) filled in with a mesh, for pictures.

A template declares its parameters with ``<default name="..." value="..."/>`` and uses them as
``$name``. :func:`load_scene` writes the mesh as OBJ + texture PNG into a temporary folder and fills
in the parameters the template declares among:

    mesh     path of the OBJ file (faces oriented for one-sided emitters, see ``orient_faces``)
    texture  path of the texture PNG (a mesh without texture gets its vertex colours baked into one)
    ground   height (y) of the mesh's lowest point, for templates with a ground plane

Every other parameter (``spp``, ``width``, ``height``, ...) is passed through to ``mi.load_file``.
Templates render linear radiance; write EXR as is and PNG through the sRGB transfer function
(:func:`apap_mi.render.srgb.linear_to_srgb`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tempfile
from pathlib import Path

import numpy as np

import apap_mi  # noqa: F401  (selects libLLVM before drjit is imported)
from apap_mi._llvm import require_libllvm
from apap_mi.geometry.mesh import Mesh, load_mesh, save_obj
from apap_mi.render.cameras import camera_frame, turntable_views
from apap_mi.render.renderer import orient_faces

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
"""The shipped templates: 2d.xml, 3d_four_view.xml, pbr_compare.xml."""

_DEFAULT = re.compile(r"<default\s+name\s*=\s*\"([^\"]+)\"")


def template_path(template: str | Path) -> Path:
    """A template file: a path, or the name of a shipped template ('2d', 'pbr_compare', ...)."""
    path = Path(template)
    if path.is_file():
        return path
    shipped = SCENES_DIR / (path.name if path.suffix == ".xml" else f"{path.name}.xml")
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in SCENES_DIR.glob("*.xml"))
    raise FileNotFoundError(f"scene template '{template}' not found; give a path to an XML file or one of {names}")


def template_parameters(path: str | Path) -> list[str]:
    """Names the template declares with ``<default name=...>``."""
    return _DEFAULT.findall(Path(path).read_text())


def bake_vertex_colors(mesh: Mesh, cell: int = 4) -> Mesh:
    """The mesh with UVs and a texture that reproduce its vertex colours (one atlas cell per face).

    Each face gets a right triangle in its own ``cell`` x ``cell`` texel block; every texel of the
    block holds the barycentric blend of the face's corner colours (clamped to the triangle), so
    bilinear lookups near the triangle's edges stay within the face's colours.
    """
    n = len(mesh.F)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    W, H = cols * cell, rows * cell
    k = np.arange(n)
    x0, y0 = (k % cols) * cell, (k // cols) * cell  # texel corner of each cell, y down
    lo, hi = 0.5, cell - 0.5  # triangle corners at texel centres of the cell
    corners = np.stack([np.stack([x0 + lo, y0 + lo], 1), np.stack([x0 + hi, y0 + lo], 1),
                        np.stack([x0 + lo, y0 + hi], 1)], axis=1)  # (F, 3, 2) pixels
    # barycentric coordinates of the texel centres of one cell w.r.t. that right triangle
    t = np.arange(cell) + 0.5
    ty, tx = np.meshgrid(t, t, indexing="ij")
    b1 = (tx - lo) / (hi - lo)
    b2 = (ty - lo) / (hi - lo)
    b = np.clip(np.stack([1.0 - b1 - b2, b1, b2], -1), 0.0, None)
    b /= b.sum(-1, keepdims=True)  # (cell, cell, 3)
    C = mesh.vertex_colors()[mesh.F]  # (F, 3 corners, 3 rgb)
    blocks = np.einsum("ijc,fcr->fijr", b, C)  # (F, cell, cell, 3)
    tex = np.zeros((rows, cols, cell, cell, 3), dtype=np.float32)
    tex.reshape(rows * cols, cell, cell, 3)[:n] = blocks
    tex = tex.transpose(0, 2, 1, 3, 4).reshape(H, W, 3)
    TC = corners.reshape(-1, 2) / np.array([W, H])
    TC[:, 1] = 1.0 - TC[:, 1]  # OBJ convention: v = 0 at the bottom row
    FTC = np.arange(3 * n).reshape(n, 3)
    return dataclasses.replace(mesh, TC=TC, FTC=FTC, texture=tex, log=list(mesh.log))


def write_mesh_files(mesh: Mesh, folder: str | Path) -> dict[str, str]:
    """Write the mesh as ``mesh.obj`` + ``mesh_texture.png`` for a template; returns the parameters."""
    folder = Path(folder)
    textured = mesh if mesh.has_texture else bake_vertex_colors(mesh)
    F = orient_faces(textured.V, textured.F, textured.is_planar)
    flip = np.any(F != textured.F, axis=1)
    FTC = textured.FTC.copy()
    FTC[flip] = FTC[flip][:, [0, 2, 1]]
    textured = dataclasses.replace(textured, F=F, FTC=FTC, log=list(textured.log))
    obj = save_obj(textured, folder / "mesh.obj", input_units=False)
    return {"mesh": str(obj), "texture": str(folder / "mesh_texture.png"), "ground": f"{float(mesh.V[:, 1].min()):.6g}"}


def _param_str(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (tuple, list, np.ndarray)):
        return ", ".join(f"{float(v):.9g}" for v in value)
    return str(value)


def load_scene(template: str | Path, mesh: Mesh | str | Path | None = None, variant: str = "llvm_ad_rgb", **params):
    """``mi.load_file`` of a template with a mesh filled in.

    Args:
        template: a path or the name of a shipped template.
        mesh: a :class:`Mesh` (positions as they are: normalised meshes fit the templates' cameras)
            or a mesh file (loaded and normalised with ``load_mesh``).
        variant: Mitsuba variant, set process-wide with ``mi.set_variant``.
        params: further template parameters, e.g. ``spp=16, width=64, height=64``; tuples become
            comma-separated lists (``background=(1, 1, 1)``).
    """
    if variant.startswith("llvm"):
        require_libllvm()
    import mitsuba as mi

    path = template_path(template)
    mi.set_variant(variant)
    declared = set(template_parameters(path))
    unknown = sorted(set(params) - declared)
    if unknown:
        raise ValueError(f"template {path.name} has no parameter(s) {unknown}; it declares {sorted(declared)}")
    with tempfile.TemporaryDirectory(prefix="apap_mi_scene_") as tmp:
        if mesh is not None:
            if not isinstance(mesh, Mesh):
                mesh = load_mesh(mesh)
            for key, value in write_mesh_files(mesh, tmp).items():
                if key in declared and key not in params:
                    params[key] = value
        # optimize=False keeps every object's id (merging would drop the keys mi.traverse shows)
        return mi.load_file(str(path), optimize=False, **{k: _param_str(v) for k, v in params.items()})


def sensor_position(sensor) -> tuple[float, float, float]:
    """World position of a Mitsuba sensor's pinhole."""
    M = np.array(sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    return tuple(float(x) for x in M[:3, 3])


def render_template_views(scene, views: int | None = None, spp: int | None = None, seed: int = 0) -> list[np.ndarray]:
    """Linear radiance images (H, W, 3) of a loaded template: every sensor it declares, or a turntable
    of ``views`` positions about the y axis starting from its first sensor (looking at the origin)."""
    import mitsuba as mi

    sensors = scene.sensors()
    kwargs = {} if spp is None else {"spp": int(spp)}
    if views is None:
        return [np.array(mi.render(scene, sensor=i, seed=seed, **kwargs), dtype=np.float32) for i in range(len(sensors))]
    params = mi.traverse(scene)
    key = f"{sensors[0].id()}.to_world"
    if key not in params:
        raise ValueError(f"the template's first sensor needs an id for a turntable (no parameter '{key}')")
    images = []
    for origin in turntable_views(views, start=sensor_position(sensors[0])):
        camera_frame(origin)  # raises for a camera on the y axis
        params[key] = mi.Transform4f().look_at(origin=list(origin), target=[0, 0, 0], up=[0, 1, 0])
        params.update()
        images.append(np.array(mi.render(scene, sensor=0, seed=seed, **kwargs), dtype=np.float32))
    return images
