"""The plausibility metrics of one edit's result: one row of a results table."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from apap_mi.edit import Edit
from apap_mi.geometry.mesh import Mesh
from apap_mi.metrics.family_fit import FamilyFitConfig, family_distance
from apap_mi.metrics.shapes import chamfer, handle_error, silhouette_iou_distance

CHAMFER_SAMPLES = 10000
"""Surface samples per shape of the Chamfer distance to the intended shape."""


def edit_metrics(source: Mesh, V: np.ndarray, edit: Edit | None = None, target: Mesh | None = None,
                 category: str | None = None, family_starts: Sequence = (),
                 fit: FamilyFitConfig = FamilyFitConfig()) -> dict[str, float]:
    """What the results tables report for the result ``V`` (V, 3) of editing ``source`` (normalised units).

    Args:
        source: the mesh that was edited (its faces are the result's; planar means a 2D edit).
        V: the result's vertices.
        edit: the edit (its handles K_h and targets T_h); None: no handle error.
        target: the intended shape build(θ') in the source's frame, where known.
        category: the APAP-Synth family, where known.
        family_starts: θ values the searches of the distance to the family start from (θ and θ').
        fit: the sizes of those searches.

    Returns:
        ``handle_error`` (mean ||V[K_h] - T_h||) with an edit; with ``target``, ``chamfer_to_intended``
        (symmetric Chamfer) and, in 2D, ``iou_distance_to_intended`` (1 - silhouette IoU); with
        ``category``, ``family_distance`` (:func:`~apap_mi.metrics.family_distance`) and
        ``family_fit_seconds``.
    """
    result = source.with_vertices(V)
    out: dict[str, float] = {}
    if edit is not None:
        out["handle_error"] = handle_error(V, edit.handle_ids, edit.handle_targets)
    if target is not None:
        out["chamfer_to_intended"] = chamfer(V, source.F, target.V, target.F, n=CHAMFER_SAMPLES)
        if source.is_planar:
            out["iou_distance_to_intended"] = silhouette_iou_distance(result, target)
    if category is not None:
        fit_result = family_distance(result, category, family_starts, fit)
        out["family_distance"] = fit_result.distance
        out["family_fit_seconds"] = fit_result.seconds
    return out
