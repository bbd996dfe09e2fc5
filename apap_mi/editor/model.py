"""The editor's state without any user interface: picks on one mesh, the click mode, the selection, undo.

A pick is a vertex of the mesh: a handle (in K_h, with its target T_h, and optionally a rotation with
its pivot and fade-out radius, as in the edit JSON) or an anchor (in K_a, kept where it is).
Everything is in the mesh's normalised units; :meth:`EditModel.to_edit` gives the
:class:`apap_mi.edit.Edit` that ``apap-mi deform`` runs, and :meth:`EditModel.save` writes the edit JSON
that ``deform --edit`` reads (positions in the mesh file's units, snapped back to the same vertices).
A click in the view is a ray; :func:`ray_pick` turns it into the vertex nearest the surface point hit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apap_mi.edit import DEFAULT_REGION_RADIUS, Edit, EditError, write_edit_json
from apap_mi.geometry.mesh import Mesh

MODES = ("handle", "anchor")
"""What a click on the surface adds."""

UNDO_LIMIT = 200
"""Snapshots kept for undo."""


@dataclass(frozen=True)
class Handle:
    """A handle vertex and its target T_h (normalised units), and the rotation it may carry."""

    vertex: int
    target: tuple[float, float, float]
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Axis-angle rotation (radians) carried to the faces around the handle (``--init transforms``)."""
    pivot: tuple[float, float, float] | None = None
    """Pivot of the rotation (normalised units); None: the handle vertex."""
    radius: float = 0.0
    """Geodesic fade-out width of the rotation beyond the pivot (normalised units); 0 without a rotation."""


@dataclass(frozen=True)
class Picks:
    """The edit being built: what undo restores. Handles and anchors keep the order they were picked in."""

    handles: tuple[Handle, ...] = ()
    anchors: tuple[int, ...] = ()
    region_radius: float = DEFAULT_REGION_RADIUS


Selection = tuple[str, int]
"""('handle', k) or ('anchor', k): the k-th handle or anchor of :attr:`EditModel.picks`."""


class EditModel:
    """Picks on ``mesh`` with a click mode, a selection and an undo/redo history.

    Every change goes through a method that records the previous :class:`Picks` for :meth:`undo`,
    except :meth:`set_target` with ``record=False`` (the updates of one drag, recorded once at its start).
    """

    def __init__(self, mesh: Mesh, edit: Edit | None = None):
        self.mesh = mesh
        self.picks = Picks() if edit is None else picks_from_edit(edit, mesh)
        self.mode = "handle"
        self.selected: Selection | None = None
        self._undo: list[Picks] = []
        self._redo: list[Picks] = []

    # -- changes ---------------------------------------------------------------------------------

    def _change(self, picks: Picks) -> None:
        self._undo = (self._undo + [self.picks])[-UNDO_LIMIT:]
        self._redo = []
        self.picks = picks

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise EditError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode = mode

    def click(self, vertex: int) -> str:
        """A click on ``vertex``: select the pick already there, else add one of the current mode.

        Returns what happened, in words (for the panel).
        """
        vertex = self._check_vertex(vertex)
        existing = self.find(vertex)
        if existing is not None:
            self.selected = existing
            return f"selected {existing[0]} {existing[1] + 1} (vertex {vertex})"
        if self.mode == "handle":
            self.add_handle(vertex)
            return f"added handle {len(self.picks.handles)} at vertex {vertex}: drag its target with the gizmo"
        self.add_anchor(vertex)
        return f"added anchor {len(self.picks.anchors)} at vertex {vertex}"

    def add_handle(self, vertex: int, target=None) -> None:
        """Add a handle at ``vertex`` whose target starts at the vertex (no displacement) unless given."""
        vertex = self._check_vertex(vertex)
        self._check_free(vertex)
        target = self.mesh.V[vertex] if target is None else target
        self._change(dataclasses.replace(self.picks, handles=self.picks.handles + (Handle(vertex, self._target(target)),)))
        self.selected = ("handle", len(self.picks.handles) - 1)

    def add_anchor(self, vertex: int) -> None:
        vertex = self._check_vertex(vertex)
        self._check_free(vertex)
        self._change(dataclasses.replace(self.picks, anchors=self.picks.anchors + (vertex,)))
        self.selected = ("anchor", len(self.picks.anchors) - 1)

    def set_target(self, k: int, target, record: bool = True) -> None:
        """Move handle ``k``'s target to ``target`` (3,); on a planar mesh it stays in the plane z = 0."""
        handles = list(self.picks.handles)
        if not 0 <= k < len(handles):
            raise EditError(f"there is no handle {k + 1}: the edit has {len(handles)}")
        handles[k] = dataclasses.replace(handles[k], target=self._target(target))
        picks = dataclasses.replace(self.picks, handles=tuple(handles))
        if record:
            self._change(picks)
        else:
            self.picks = picks

    def set_rotation(self, k: int, rotation, radius: float, pivot=None) -> None:
        """Give handle ``k`` a rotation (axis-angle (3,), radians) fading out over ``radius`` beyond ``pivot``.

        ``pivot`` None: the handle vertex. A zero rotation (with radius 0) removes it. Checked as the
        edit JSON is (:meth:`apap_mi.edit.Edit.validate`): a 2D mesh turns about z only.
        """
        handles = list(self.picks.handles)
        if not 0 <= k < len(handles):
            raise EditError(f"there is no handle {k + 1}: the edit has {len(handles)}")
        omega = tuple(float(x) for x in np.asarray(rotation, dtype=np.float64).reshape(3))
        pivot = None if pivot is None else tuple(float(x) for x in np.asarray(pivot, dtype=np.float64).reshape(3))
        handles[k] = dataclasses.replace(handles[k], rotation=omega, pivot=pivot, radius=float(radius))
        picks = dataclasses.replace(self.picks, handles=tuple(handles))
        _edit_of(picks, self.mesh).validate(len(self.mesh.V), self.mesh.V)  # before it is recorded
        self._change(picks)

    def set_region_radius(self, radius: float) -> None:
        radius = float(radius)
        if not (radius >= 0 and np.isfinite(radius)):
            raise EditError(f"the region radius must be a finite number >= 0, got {radius}")
        if radius != self.picks.region_radius:
            self._change(dataclasses.replace(self.picks, region_radius=radius))

    def select(self, selection: Selection | None) -> None:
        if selection is not None:
            kind, k = selection
            if k not in range(len(self.picks.handles if kind == "handle" else self.picks.anchors)):
                raise EditError(f"there is no {kind} {k + 1}")
        self.selected = selection

    def delete_selected(self) -> str:
        if self.selected is None:
            raise EditError("nothing is selected: click a handle or an anchor first")
        kind, k = self.selected
        if kind == "handle":
            picks = dataclasses.replace(self.picks, handles=self.picks.handles[:k] + self.picks.handles[k + 1:])
        else:
            picks = dataclasses.replace(self.picks, anchors=self.picks.anchors[:k] + self.picks.anchors[k + 1:])
        self._change(picks)
        self.selected = None
        return f"deleted {kind} {k + 1}"

    def clear(self) -> None:
        self._change(dataclasses.replace(self.picks, handles=(), anchors=()))
        self.selected = None

    def load(self, edit: Edit) -> None:
        """Replace the picks by ``edit``'s (undoable)."""
        self._change(picks_from_edit(edit, self.mesh))
        self.selected = None

    def undo(self) -> bool:
        """Go back one change; False when there is none."""
        if not self._undo:
            return False
        self._redo.append(self.picks)
        self.picks = self._undo.pop()
        self.selected = None
        return True

    def redo(self) -> bool:
        if not self._redo:
            return False
        self._undo.append(self.picks)
        self.picks = self._redo.pop()
        self.selected = None
        return True

    # -- reading ---------------------------------------------------------------------------------

    def find(self, vertex: int) -> Selection | None:
        """The pick at ``vertex``, if any."""
        for k, h in enumerate(self.picks.handles):
            if h.vertex == vertex:
                return ("handle", k)
        if vertex in self.picks.anchors:
            return ("anchor", self.picks.anchors.index(vertex))
        return None

    def to_edit(self) -> Edit:
        """The :class:`Edit` of the picks, validated (an edit ``deform`` can run; the message says what is missing)."""
        return _edit_of(self.picks, self.mesh).validate(len(self.mesh.V), self.mesh.V)

    def to_json(self) -> dict:
        """The edit JSON (mesh file units), as :meth:`save` writes it."""
        return self.to_edit().to_json(self.mesh)

    def save(self, path: str | Path) -> Path:
        """Write the edit JSON that ``apap-mi deform --edit PATH`` reads."""
        return write_edit_json(self.to_edit(), self.mesh, path)

    def _check_vertex(self, vertex) -> int:
        vertex = int(vertex)
        if not 0 <= vertex < len(self.mesh.V):
            raise EditError(f"vertex {vertex} is out of range: the mesh has {len(self.mesh.V)} vertices")
        return vertex

    def _check_free(self, vertex: int) -> None:
        existing = self.find(vertex)
        if existing is not None:
            raise EditError(f"vertex {vertex} is already {existing[0]} {existing[1] + 1}; a vertex can only be one pick")

    def _target(self, target) -> tuple[float, float, float]:
        t = np.asarray(target, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise EditError(f"a handle target must be finite, got {t.tolist()}")
        if self.mesh.is_planar:
            t[2] = 0.0  # a 2D edit moves handles within the plane
        return (float(t[0]), float(t[1]), float(t[2]))


def _edit_of(p: Picks, mesh: Mesh) -> Edit:
    """The :class:`Edit` of picks on ``mesh`` (not validated)."""
    return Edit(
        handle_ids=np.array([h.vertex for h in p.handles], dtype=np.int64),
        handle_targets=np.array([h.target for h in p.handles], dtype=np.float64).reshape(-1, 3),
        anchor_ids=np.array(p.anchors, dtype=np.int64),
        anchor_targets=mesh.V[list(p.anchors)].reshape(-1, 3),
        region_radius=p.region_radius,
        handle_rotations=np.array([h.rotation for h in p.handles], dtype=np.float64).reshape(-1, 3),
        handle_pivots=np.array([h.pivot if h.pivot is not None else (np.nan,) * 3 for h in p.handles],
                               dtype=np.float64).reshape(-1, 3),
        handle_radii=np.array([h.radius for h in p.handles], dtype=np.float64),
    )


def _floats(x) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


def picks_from_edit(edit: Edit, mesh: Mesh) -> Picks:
    """The :class:`Picks` of an edit on ``mesh`` (its anchors stay at their vertices)."""
    edit.validate(len(mesh.V), mesh.V)
    handles = tuple(
        Handle(int(i), _floats(t), rotation=_floats(r), pivot=None if np.isnan(p).any() else _floats(p), radius=float(rad))
        for i, t, r, p, rad in zip(edit.handle_ids, edit.handle_targets, edit.handle_rotations, edit.handle_pivots,
                                   edit.handle_radii))
    moved = np.linalg.norm(edit.anchor_targets - mesh.V[edit.anchor_ids], axis=1) if len(edit.anchor_ids) else []
    if np.any(np.asarray(moved) > 1e-9):
        raise EditError("the edit moves an anchor away from its vertex; the editor keeps anchors where they are "
                        "(make that vertex a handle instead)")
    return Picks(handles=handles, anchors=tuple(int(i) for i in edit.anchor_ids), region_radius=edit.region_radius)


# ----------------------------------------------------------------------------------------------
# Clicks: rays onto the surface


def ray_triangle_hits(V: np.ndarray, F: np.ndarray, origin, direction) -> tuple[np.ndarray, np.ndarray]:
    """Distances along the ray to every triangle it crosses (Moller-Trumbore, both sides of each face).

    Args:
        V: (N, 3) positions. F: (F, 3) faces. origin, direction: (3,) the ray (direction need not be unit).

    Returns:
        ``faces`` (K,) the faces hit and ``t`` (K,) the ray parameter of each hit (t > 0), nearest first.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-9
    hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 0)
    faces = np.flatnonzero(hit)
    order = np.argsort(t[faces])
    return faces[order], t[faces][order]


def ray_pick(V: np.ndarray, F: np.ndarray, origin, direction) -> tuple[int, np.ndarray] | None:
    """The vertex a click picks: of the first triangle the ray hits, the corner nearest the hit point.

    The corner of the hit face rather than the nearest vertex overall, so a click on a thin part never
    picks a vertex on its far side. Returns ``(vertex, hit point (3,))``, or None when the ray misses.
    """
    faces, t = ray_triangle_hits(V, F, origin, direction)
    if len(faces) == 0:
        return None
    point = np.asarray(origin, dtype=np.float64) + t[0] * np.asarray(direction, dtype=np.float64)
    corners = F[faces[0]]
    vertex = int(corners[np.argmin(np.linalg.norm(V[corners] - point, axis=1))])
    return vertex, point
