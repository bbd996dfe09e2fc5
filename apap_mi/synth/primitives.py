"""Solid primitives and the step that turns a union of parts into one deformable triangle mesh.

Objects are built in metres, standing on the floor (y = 0, +y up), centred in x and z, with their
informative side view in the xy plane (the project's 2D rig looks along -z). Every primitive is a
``manifold3d.Manifold``, so unions and differences stay watertight and 2-manifold. Booleans leave
long slivers along intersection curves, which the Poisson system of the deformation handles badly;
:func:`assemble` therefore refines and then remeshes isotropically (Botsch & Kobbelt 2004, through
gpytoolbox) with the new vertices projected back onto the exact union.
"""

from __future__ import annotations

from dataclasses import dataclass

import manifold3d as m3
import numpy as np

CIRCULAR_SEGMENTS = 48
"""Segments of every round primitive before remeshing (the remesher resamples them anyway)."""


@dataclass(frozen=True)
class Part:
    """One named, coloured solid of an object.

    Attributes:
        name: the part's role ("top", "leg", "shade"); edits name the parts they move.
        solid: the part as a closed manifold, in metres.
        color: (3,) linear RGB in [0, 1] given to the vertices on this part's surface.
    """

    name: str
    solid: m3.Manifold
    color: tuple[float, float, float]


class BuildError(RuntimeError):
    """A parameter set whose parts do not form one connected solid (a bug in a family's ranges)."""


# ----------------------------------------------------------------------------------------------
# Primitives (metres, +y up)


def box(lo, hi) -> m3.Manifold:
    """Axis-aligned box with corners ``lo`` and ``hi`` (3,)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if np.any(hi <= lo):
        raise ValueError(f"box needs hi > lo on every axis, got lo={lo}, hi={hi}")
    return m3.Manifold.cube(list(hi - lo)).translate(list(lo))


def cylinder(x: float, z: float, y0: float, y1: float, r0: float, r1: float | None = None) -> m3.Manifold:
    """Vertical cylinder (or frustum from radius ``r0`` at ``y0`` to ``r1`` at ``y1``) on the axis (x, z)."""
    r1 = r0 if r1 is None else r1
    if y1 <= y0 or r0 <= 0 or r1 < 0:
        raise ValueError(f"cylinder needs y1 > y0 and positive radii, got y0={y0}, y1={y1}, r0={r0}, r1={r1}")
    # manifold's cylinders run along +z: turn them to +y (rotate -90 degrees about x maps +z to +y).
    c = m3.Manifold.cylinder(y1 - y0, r0, r1, CIRCULAR_SEGMENTS)
    return c.rotate([-90.0, 0.0, 0.0]).translate([x, y0, z])


def bar(p0, p1, r: float) -> m3.Manifold:
    """Round bar of radius ``r`` from point ``p0`` to point ``p1`` (3,) (a cylinder along any axis)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length <= 0 or r <= 0:
        raise ValueError("bar needs two distinct points and a positive radius")
    c = m3.Manifold.cylinder(length, r, r, CIRCULAR_SEGMENTS)  # along +z from the origin
    z = d / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.column_stack([x, y, z, p0])  # (3, 4) affine: columns are the images of the axes
    return c.transform(M.tolist())


def ellipsoid(center, radii, axes=None) -> m3.Manifold:
    """Ellipsoid with semi-axes ``radii`` (3,) along the columns of ``axes`` (3, 3) (default x, y, z).

    Equal radii give a sphere. ``axes`` must be orthonormal (a rotation's columns).
    """
    radii = np.asarray(radii, dtype=np.float64)
    if radii.shape != (3,) or np.any(radii <= 0):
        raise ValueError(f"ellipsoid needs three positive radii, got {radii}")
    axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
    if not np.allclose(axes.T @ axes, np.eye(3), atol=1e-9):
        raise ValueError("ellipsoid axes must be orthonormal")
    s = m3.Manifold.sphere(1.0, CIRCULAR_SEGMENTS)
    M = np.column_stack([axes * radii, np.asarray(center, dtype=np.float64)])  # (3, 4) affine
    return s.transform(M.tolist())


def revolve(profile: np.ndarray) -> m3.Manifold:
    """Solid of revolution about the y axis from a closed profile ``(N, 2)`` of (radius, height) points.

    The profile is a simple polygon in the half-plane radius >= 0 (counter-clockwise or not: the
    cross-section is re-oriented by manifold's fill rule).
    """
    profile = np.asarray(profile, dtype=np.float64)
    if profile.ndim != 2 or profile.shape[1] != 2 or len(profile) < 3:
        raise ValueError(f"profile must be (N >= 3, 2) (radius, height) points, got {profile.shape}")
    if profile[:, 0].min() < 0:
        raise ValueError("profile radii must be >= 0 (the axis of revolution is radius 0)")
    cs = m3.CrossSection([profile], m3.FillRule.NonZero)
    # revolve() turns the section's y axis into z; rotate +z back to +y.
    return m3.Manifold.revolve(cs, CIRCULAR_SEGMENTS).rotate([-90.0, 0.0, 0.0])


def torus(center, major: float, minor: float, plane: str = "xy") -> m3.Manifold:
    """Ring of tube radius ``minor`` around a circle of radius ``major`` centred at ``center``.

    ``plane`` is the plane the ring lies in: "xy" (a mug handle seen from the side) or "xz" (a
    horizontal foot ring).
    """
    if not 0 < minor < major:
        raise ValueError(f"torus needs 0 < minor < major, got minor={minor}, major={major}")
    # The tube is thin: half the segments around it keep its error under 1% of its radius.
    t = np.linspace(0.0, 2 * np.pi, CIRCULAR_SEGMENTS // 2, endpoint=False)
    circle = np.column_stack([major + minor * np.cos(t), minor * np.sin(t)])
    ring = m3.Manifold.revolve(m3.CrossSection([circle]), CIRCULAR_SEGMENTS)  # in the xy plane, axis z
    if plane == "xz":
        ring = ring.rotate([-90.0, 0.0, 0.0])
    elif plane != "xy":
        raise ValueError(f"plane must be 'xy' or 'xz', got {plane!r}")
    return ring.translate([float(c) for c in center])


def union(solids) -> m3.Manifold:
    """Boolean union of manifolds (batched: one call instead of a chain of pairwise unions)."""
    solids = list(solids)
    return m3.Manifold.batch_boolean(solids, m3.OpType.Add) if len(solids) > 1 else solids[0]


# ----------------------------------------------------------------------------------------------
# Assembly


def _arrays(solid: m3.Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = solid.to_mesh()
    V = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    F = np.asarray(mesh.tri_verts, dtype=np.int64)
    return V, F


def target_edge_length(area: float, n_vertices: int) -> float:
    """Edge length h of an equilateral mesh of ``area`` with about ``n_vertices`` vertices.

    A closed triangle mesh has about 2V faces, each of area sqrt(3)/4 h^2.
    """
    return float(np.sqrt(area / (2.0 * n_vertices * np.sqrt(3.0) / 4.0)))


def union_arrays(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3), (F, 3) of the exact union of the parts (booleans only, no remeshing).

    Cheap (milliseconds): used where a dense sampling of the surface is all that is needed, e.g. the
    distance to a family, where many parameter sets are built.
    """
    return _arrays(union([p.solid for p in parts]))


def label_vertices(V: np.ndarray, parts: list[Part]) -> np.ndarray:
    """(V,) index of the part whose surface each point of ``V`` (V, 3) lies closest to."""
    import igl

    best = np.full(len(V), np.inf)
    labels = np.zeros(len(V), dtype=np.int64)
    for i, part in enumerate(parts):
        Vp, Fp = _arrays(part.solid)
        d2 = igl.point_mesh_squared_distance(V, Vp, Fp)[0]
        closer = d2 < best - 1e-14  # ties (points on two parts' surfaces) go to the earlier part
        best[closer] = d2[closer]
        labels[closer] = i
    return labels


def assemble(parts: list[Part], n_vertices: int = 6000, max_edge: float = np.inf, iterations: int = 6):
    """Union the parts into ONE watertight manifold and remesh it isotropically.

    Args:
        parts: the object's parts (metres).
        n_vertices: aimed-at vertex count; the edge length follows from the surface area.
        max_edge: an upper bound on the edge length (so thin round parts keep their roundness).
        iterations: remeshing iterations (split, collapse, flip, relax, project).

    Returns:
        V (V, 3) float64 metres, F (F, 3) int64, labels (V,) int64 part index per vertex.
    """
    solid = union([p.solid for p in parts])
    n_components = len(solid.decompose())
    if n_components != 1:
        raise BuildError(
            f"the parts {[p.name for p in parts]} form {n_components} separate solids, not one; "
            "the family's parameter ranges let parts drift apart"
        )
    h = min(target_edge_length(solid.surface_area(), n_vertices), max_edge)
    # Refining first gives the remesher a dense copy of the exact surface to project onto, and keeps
    # it from collapsing thin plates whose faces would otherwise hold a single long triangle. The
    # refined booleans hold zero-area needles that, for some refinement lengths, derail the remesher
    # (edges tens of h long that it then keeps splitting): one iteration shows it, so each try is
    # probed first and the refinement varied until the result passes.
    problem = "not tried"
    for factor in REFINE_FACTORS:
        V0, F0 = _arrays(solid.refine_to_length(factor * h))
        V, F = _remesh(V0, F0, h, 1)
        E = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
        if not np.all(np.isfinite(E)) or E.max() > PROBE_MAX_EDGE * h:
            problem = f"first iteration left an edge of {np.nanmax(E) / h:.1f} h"
            continue
        # the full run starts again from the refined union, so it projects onto the exact surface
        V, F = _remesh(V0, F0, h, iterations)
        problem = remesh_problem(V, F, h)
        if problem is None:
            return V, F, label_vertices(V, parts)
    raise BuildError(f"remeshing the union of {[p.name for p in parts]} failed ({problem}) for every refinement tried")


def _remesh(V: np.ndarray, F: np.ndarray, h: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    import gpytoolbox

    V, F = gpytoolbox.remesh_botsch(V, F.astype(np.int32), i=iterations, h=h, project=True)
    return np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64)


PROBE_MAX_EDGE = 6.0
"""After one remeshing iteration, an edge longer than this many h means the remesher went astray."""

REFINE_FACTORS = (1.0, 2.0, 1.3, 0.8, 3.0)
"""Refinement lengths (times the target edge length h) tried in turn before remeshing."""


def remesh_problem(V: np.ndarray, F: np.ndarray, h: float, min_angle: float = 15.0) -> str | None:
    """What is wrong with a remeshed closed surface, or None: closed 2-manifold, edges <= 3h, angles."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = E[:, 0] * len(V) + E[:, 1]
    if len(np.unique(key)) != len(key) or not np.isin(E[:, 1] * len(V) + E[:, 0], key).all():
        return "not a closed, consistently oriented 2-manifold"
    L = np.linalg.norm(V[E[:, 1]] - V[E[:, 0]], axis=1)
    if not np.all(np.isfinite(L)) or L.max() > 3.0 * h:
        return f"longest edge {L.max() / h:.1f} h"
    a, b, c = L.reshape(3, -1)  # per face: |v0 v1|, |v1 v2|, |v2 v0|
    cos_a = np.clip((b**2 + c**2 - a**2) / np.maximum(2 * b * c, 1e-300), -1, 1)  # angle opposite a
    cos_b = np.clip((a**2 + c**2 - b**2) / np.maximum(2 * a * c, 1e-300), -1, 1)
    cos_c = np.clip((a**2 + b**2 - c**2) / np.maximum(2 * a * b, 1e-300), -1, 1)
    smallest = np.degrees(np.arccos(np.max(np.stack([cos_a, cos_b, cos_c]), axis=0))).min()
    if smallest < min_angle:
        return f"smallest angle {smallest:.1f} degrees"
    return None
