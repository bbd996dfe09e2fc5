"""Geometric baselines compared against APAP: ARAP (Sorkine & Alexa 2007) through libigl."""

from __future__ import annotations

import numpy as np

from apap_mi.edit import Edit
from apap_mi.geometry.mesh import Mesh
from apap_mi.geometry.poisson import check_anchored_components


def arap(mesh: Mesh, edit: Edit, max_iter: int = 10) -> Mesh:
    """ARAP deformation with handles and anchors as hard constraints (the paper's comparison).

    libigl's ``arap_precomputation``/``arap_solve`` with the spokes energy and its default number of
    local-global iterations (10). A planar mesh is deformed in 2D (z stays 0).

    Returns a mesh with the same faces, UVs and texture as ``mesh``.
    """
    import igl

    edit.validate(len(mesh.V))
    b = np.concatenate([edit.handle_ids, edit.anchor_ids])
    bc = np.concatenate([edit.handle_targets, edit.anchor_targets])
    check_anchored_components(mesh.F, len(mesh.V), b)  # each piece needs a constraint, as Poisson
    dim = 2 if mesh.is_planar else 3
    V0 = np.ascontiguousarray(mesh.V[:, :dim])
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
    data.max_iter = int(max_iter)
    igl.arap_precomputation(V0, mesh.F, dim, b.astype(np.int32), data)
    U = igl.arap_solve(np.ascontiguousarray(bc[:, :dim]), data, V0.copy())
    V = np.zeros_like(mesh.V)
    V[:, :dim] = U
    return mesh.with_vertices(V)


def run_arap_to_folder(mesh: Mesh, edit: Edit, out, resolution: int = 256, max_iter: int = 10) -> dict:
    """ARAP with the output files of a deformation run (deformed.obj, summary.png, report.json)."""
    import time
    from pathlib import Path

    from apap_mi import outputs
    from apap_mi.deform import handle_error
    from apap_mi.geometry.mesh import save_obj

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outputs.remove_previous_outputs(out, keep_state=True)
    # The same region handles/anchors as APAP uses (supplementary Sec. B: fair comparison).
    edit_used = edit.with_regions(mesh.V, handles=mesh.is_planar, anchors=True)
    t0 = time.perf_counter()
    result = arap(mesh, edit_used, max_iter=max_iter)
    seconds = time.perf_counter() - t0
    save_obj(result, out / "deformed.obj")
    from apap_mi.render import Renderer

    renderer = Renderer(mesh, views="2d" if mesh.is_planar else "3d", resolution=resolution, spp=4)
    image = outputs.summary_image(renderer, mesh, [("ARAP", result.V)], edit)
    outputs.atomic_write_bytes(out / "summary.png", outputs.png_bytes(image))
    report = {
        "status": "complete",
        "method": "arap",
        "prior": None,
        "mesh": {"name": mesh.name, "vertices": len(mesh.V), "faces": len(mesh.F), "repairs": mesh.log},
        "iterations": max_iter,
        "seconds": seconds,
        "handle_error_before": handle_error(mesh.V, edit.handle_ids, edit.handle_targets),
        "handle_error_after": handle_error(result.V, edit.handle_ids, edit.handle_targets),
    }
    outputs.atomic_write_json(out / "report.json", report)
    return report
