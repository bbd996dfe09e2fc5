"""Checks of a deformation's result before it is written or reported as complete.

A solver can return without error and still give a mesh no one should be shown: NaN vertices, or a
mesh collapsed or blown apart by a free motion the edit leaves open. :func:`check_deformed` is the one
test every method's result passes before ``deformed.obj`` and a "complete" ``report.json`` are written.
"""

from __future__ import annotations

import numpy as np

from apap_mi.errors import UserError

MAX_SIZE_FACTOR = 10.0
"""A result's bounding-box diagonal must lie within [1/f, f] times the source's.

An edit moves handles by a fraction of the object's size, so a result 10x larger or smaller than its
source is not a deformation of it but a symptom (a free rotation, a divergent optimisation)."""

_HINT = ("Check the edit: anchor every part so it cannot move or turn freely, keep handle targets near "
         "the mesh, and lower the step sizes if an optimisation diverged.")


class DeformedMeshError(UserError, ValueError):
    """A deformation's result that is not a usable mesh; the message says what is wrong and what to try."""


def bbox_diagonal(V: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``V`` (N, 3)."""
    return float(np.linalg.norm(np.ptp(V, axis=0)))


def check_deformed(V0: np.ndarray, V: np.ndarray, what: str = "the deformation",
                   max_factor: float = MAX_SIZE_FACTOR) -> None:
    """Raise :class:`DeformedMeshError` unless ``V`` is a plausible deformation of ``V0``.

    Args:
        V0: (N, 3) source vertices.
        V: (N, 3) deformed vertices.
        what: the method's name, for the message ("ARAP").
        max_factor: bound on the ratio of bounding-box diagonals, either way (:data:`MAX_SIZE_FACTOR`).
    """
    V0, V = np.asarray(V0, dtype=np.float64), np.asarray(V, dtype=np.float64)
    if V.shape != V0.shape:
        raise DeformedMeshError(f"{what} returned {V.shape} vertices for a source of {V0.shape}")
    bad = ~np.all(np.isfinite(V), axis=1)
    if bad.any():
        raise DeformedMeshError(
            f"{what} produced {int(bad.sum())} vertices with NaN/Inf coordinates (e.g. vertex "
            f"{int(np.flatnonzero(bad)[0])}); nothing was written. {_HINT}"
        )
    d0, d = bbox_diagonal(V0), bbox_diagonal(V)
    if not (d0 / max_factor <= d <= d0 * max_factor):
        raise DeformedMeshError(
            f"{what} produced a mesh whose bounding-box diagonal is {d:.3g}, {d / d0:.3g}x the source's "
            f"{d0:.3g} (allowed: {1 / max_factor:g}x to {max_factor:g}x): the mesh collapsed or blew apart, "
            f"so nothing was written. {_HINT}"
        )
