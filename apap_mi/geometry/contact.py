"""Ground contact: the vertices a standing object rests on, which a plausible edit keeps on the ground.

An object that stands (a table on its feet, a figure on its soles) touches the ground plane with the
vertices at the bottom of its up axis. When the user anchors such a vertex, the object is pinned to that
ground; an edit that lifts a part of it (a corner of a table top) asks for a taller object, not for the
other feet to leave the floor. L_h alone cannot tell the two apart: with one anchored foot, the Poisson
solve lets the free feet rise with the top. Keeping the contact vertices at their height is the
ground-contact cue of shape editing (the preserved ground contacts of iWIRES, Gal et al. 2009), here as a
soft term of the SecondStage:

    L_c = mean over c in C of (y_c(V) - y_c(V_source))^2,

C the source's vertices within ``tolerance`` of the ground (a fraction of its height along the up axis),
less the handles, and only where an anchor lies in it. They slide freely in the ground plane (x, z), so
a wider or narrower base stays possible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UP_AXIS = 1
"""The up axis of every mesh (+y: the renderers' and the editor's up)."""


@dataclass(frozen=True)
class GroundContact:
    """The vertices an edit keeps on the ground, and the height each keeps."""

    ids: np.ndarray
    """(C,) vertex indices."""
    heights: np.ndarray
    """(C,) their source heights (coordinate ``UP_AXIS``)."""


def ground_contact(V: np.ndarray, anchor_ids, handle_ids, tolerance: float = 0.01) -> GroundContact | None:
    """The source's ground contact (module docstring) for an edit with these anchors and handles, or None
    where no anchor rests on the ground (the object is not pinned to it) or no free vertex is left on it.

    ``tolerance`` is a fraction of the source's extent along the up axis: a vertex at most that much above
    the lowest one touches the ground."""
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise ValueError(f"V must have shape (N, 3) with N >= 1, got {V.shape}")
    if not 0 <= tolerance < 1:
        raise ValueError(f"tolerance must lie in [0, 1) (a fraction of the mesh's height), got {tolerance}")
    y = V[:, UP_AXIS]
    on_ground = y <= y.min() + tolerance * (y.max() - y.min())
    anchors = np.asarray(anchor_ids, dtype=np.int64).reshape(-1)
    if not on_ground[anchors].any():
        return None
    free = on_ground.copy()
    free[anchors] = False  # fixed by the solve already
    free[np.asarray(handle_ids, dtype=np.int64).reshape(-1)] = False  # the user moves these
    ids = np.flatnonzero(free)
    if len(ids) == 0:
        return None
    return GroundContact(ids=ids, heights=y[ids].copy())
