"""Mirror symmetry: the reflection planes a source has, which a plausible edit of a made object keeps.

Most made objects (furniture, vessels, tools, figures seen from the front) are mirror symmetric, and an edit
that drags one handle of such an object (a corner of a table top up, one arm of a sofa out) asks for a
changed object (taller, wider) rather than a lopsided one: symmetry is kept by structure-aware editing
(iWIRES, Gal et al. 2009; Mitra, Pauly et al., "Symmetry in 3D geometry", 2013). L_h alone moves only the
side that is dragged. The SecondStage can keep each plane the source has, as a soft term on the
displacement D = V - V_source:

    L_sym = sum over planes of mean over v of || D_v - S D_{pi(v)} - 2 delta n ||^2,

with S the reflection's linear part (n the plane's normal: x or z; y is up and is never a mirror axis),
pi(v) the source vertex nearest v's mirror image, and delta the plane's own shift (its exact minimiser, so
the plane may move with the edit). A plane counts only where the mirrored source lies on itself: the 99th
percentile of the distances from each mirrored vertex to the nearest vertex is within ``tolerance`` mean edge
lengths (a remeshed symmetric shape gives about 0.6; a mug's handle or a chair's back on one side, 7 or
more). A shape without such a plane (most scans, an animal in a walking pose) is left alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIRROR_AXES = (0, 2)
"""Normals of the candidate planes (x and z, through the centre of the source's box; +y is up)."""


@dataclass(frozen=True)
class Reflection:
    """One mirror plane of the source and its vertex correspondence."""

    axis: int
    """The plane's normal (0: x, 2: z)."""
    mirror: np.ndarray
    """(N,) pi: for each vertex, the source vertex nearest its mirror image."""
    spread: float
    """The 99th percentile of the mirrored vertices' distances to their nearest vertex, in mean edge lengths."""


def mirror_planes(V: np.ndarray, F: np.ndarray, tolerance: float = 1.5, planar: bool = False) -> list[Reflection]:
    """The source's mirror planes among x and z through its box's centre (module docstring); ``planar`` (a 2D mesh
    in z = 0) checks x only."""
    from scipy.spatial import cKDTree

    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"need V (N, 3) and F (M, 3) with M >= 1, got {V.shape} and {F.shape}")
    if not tolerance > 0:
        raise ValueError(f"tolerance must be a positive number of edge lengths, got {tolerance}")
    edge = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=-1).mean()
    if not edge > 0:
        return []
    tree = cKDTree(V)
    planes = []
    for axis in MIRROR_AXES[:1] if planar else MIRROR_AXES:
        centre = 0.5 * (V[:, axis].max() + V[:, axis].min())
        R = V.copy()
        R[:, axis] = 2 * centre - R[:, axis]
        dist, mirror = tree.query(R)
        spread = float(np.quantile(dist, 0.99) / edge)
        if spread <= tolerance:
            planes.append(Reflection(axis=axis, mirror=mirror.astype(np.int64), spread=spread))
    return planes
