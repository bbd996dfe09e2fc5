"""Geometric baselines compared against APAP: ARAP (Sorkine & Alexa 2007) through libigl."""

from __future__ import annotations

import numpy as np

from apap_mi.checks import bbox_diagonal, check_deformed
from apap_mi.edit import Edit
from apap_mi.geometry.mesh import Mesh, face_components
from apap_mi.geometry.poisson import check_anchored_components

SPAN_TOL = 1e-6
"""Constrained targets closer than this fraction of their component's bounding-box diagonal to one point
(2D) or one line (3D) count as coincident or collinear in :func:`fix_free_rotations`."""


def fix_free_rotations(V0: np.ndarray, F: np.ndarray, V: np.ndarray, b: np.ndarray, bc: np.ndarray,
                       dim: int) -> tuple[np.ndarray, list[int]]:
    """Turn each component that its constraints leave free to rotate back towards the source.

    ARAP's energy is invariant under rotations of a component that keep its constrained targets in
    place: about a point (targets that coincide) or, in 3D, about the line through collinear targets.
    The constraints then fix the result only up to that rotation, and libigl returns whichever
    member of the family its iterations reach. This picks the member closest to the source
    (least squares over the component's vertices): the same energy, the constraints still exactly met.

    Args:
        V0: (N, 3) source vertices. V: (N, 3) ARAP result. F: (F, 3) faces.
        b: (B,) constrained vertex indices. bc: (B, 3) their targets.
        dim: 2 (planar, rotations in the xy plane) or 3.

    Returns:
        The corrected vertices and the ids of the components that were turned.
    """
    V = V.copy()
    labels = face_components(F, len(V0))
    turned = []
    for c in np.unique(labels[b]):
        P = bc[labels[b] == c, :dim]
        inside = labels == c
        tol = SPAN_TOL * bbox_diagonal(V0[inside])
        rank, axis = _affine_span(P, tol)
        if rank >= dim - 1:
            continue
        center = P.mean(axis=0)
        X, Y = V[inside, :dim] - center, V0[inside, :dim] - center
        R = _best_rotation(X, Y) if rank == 0 else _best_rotation_about(axis, X, Y)
        V[np.flatnonzero(inside)[:, None], np.arange(dim)] = X @ R.T + center
        turned.append(int(c))
    return V, turned


def _affine_span(P: np.ndarray, tol: float) -> tuple[int, np.ndarray]:
    """(dimension of the affine span of ``P`` (N, d) ignoring offsets below ``tol``, its leading direction)."""
    X = P - P.mean(axis=0)
    Vt = np.linalg.svd(X, full_matrices=False)[2] if len(P) > 1 else np.eye(P.shape[1])
    for k in range(len(Vt)):  # the largest offset from the span of the k leading directions
        if np.max(np.linalg.norm(X - X @ Vt[:k].T @ Vt[:k], axis=1)) <= tol:
            return k, Vt[0]
    return len(Vt), Vt[0]


def _best_rotation(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """The proper rotation R minimising sum ||R x_i - y_i||^2 (Kabsch), in 2D or 3D."""
    U, _, Wt = np.linalg.svd(X.T @ Y)
    D = np.eye(X.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(Wt.T @ U.T)) or 1.0
    return Wt.T @ D @ U.T


def _best_rotation_about(a: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """The rotation about the unit axis ``a`` (3,) minimising sum ||R x_i - y_i||^2 (closed form)."""
    a = a / np.linalg.norm(a)
    Xp, Yp = X - np.outer(X @ a, a), Y - np.outer(Y @ a, a)
    theta = np.arctan2(np.sum(np.cross(Xp, Yp) @ a), np.sum(Xp * Yp))
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def arap(mesh: Mesh, edit: Edit, max_iter: int = 10) -> Mesh:
    """ARAP deformation with handles and anchors as hard constraints (the paper's comparison).

    libigl's ``arap_precomputation``/``arap_solve`` with the spokes energy and its default number of
    local-global iterations (10). A planar mesh is deformed in 2D (z stays 0).

    Returns a mesh with the same faces, UVs and texture as ``mesh``. A component that the constraints
    leave free to turn (fewer than two distinct targets in 2D, or collinear ones in 3D) is turned to
    the orientation closest to the source (:func:`fix_free_rotations`).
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
    V, _ = fix_free_rotations(mesh.V, mesh.F, V, b, bc, dim)
    return mesh.with_vertices(V)


def run_arap_to_folder(mesh: Mesh, edit: Edit, out, resolution: int = 256, max_iter: int = 10,
                       config=None) -> tuple[Mesh, dict]:
    """ARAP with the output files of a deformation run (deformed.obj, summary.png, report.json).

    The constraints are the edit's as the APAP run with ``config`` uses them (region handles/anchors,
    supplementary Sec. B: a fair comparison); ``config`` None: the paper's preset.
    Returns the deformed mesh and the report (as written to ``out/report.json``).
    """
    from apap_mi.config import DeformConfig, prepare_edit

    import time
    from pathlib import Path

    from apap_mi import outputs
    from apap_mi.metrics import handle_error
    from apap_mi.geometry.mesh import save_obj

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outputs.remove_previous_outputs(out, keep_state=True)
    edit_used = prepare_edit(mesh, edit, (config or DeformConfig(prior="none")).resolved(mesh, edit))
    t0 = time.perf_counter()
    result = arap(mesh, edit_used, max_iter=max_iter)
    seconds = time.perf_counter() - t0
    check_deformed(mesh.V, result.V, what="ARAP")  # before anything says "complete"
    save_obj(result, out / "deformed.obj")
    renderer = outputs.picture_renderer(mesh, "2d" if mesh.is_planar else "3d", resolution)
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
    return result, report
