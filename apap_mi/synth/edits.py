"""Edits with known plausible answers: source build(θ), handle and anchor, intended target build(θ').

The handle is the vertex of build(θ), on the part that moves, nearest the edit's semantic point
(a corner of the table top); its target is where that semantic point lies in build(θ') plus the
vertex's small offset from it. The intended shape build(θ') is translated so the semantic anchor
stays put, and expressed in the SOURCE's normalised frame: normalising it on its own would rescale
the very change the edit asks for.

An edit that turns parts (an articulation or a bend, :class:`~apap_mi.synth.family.Turn`) also gives
its handle the rotation, pivot and fade-out radius of that turn, and the handle's small offset from
the semantic point turns with it. :func:`make_combined_edit` applies several edits of one sample at
once (one handle each: a leg and the tail), its intended shape build(θ) with all their changes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from apap_mi.geometry.mesh import Mesh, boundary_vertices, unit_box
from apap_mi.synth.catalog import family
from apap_mi.synth.family import Family, as_dict
from apap_mi.synth.planar import PlanarConfig, planar_from_mesh

REGION_RADIUS = 0.01
"""r of the paper's benchmark (normalised units), written into the edit JSON."""

MIN_DISPLACEMENT = 0.01
"""Edits whose handle moves less than this (normalised units) in a view are not offered for it."""


@dataclass
class SynthEdit:
    """One APAP-Synth edit in 3D or 2D, everything in the source's normalised units.

    Attributes:
        category / seed / edit_name: what was built (``family(category).sample(seed)``, then the edit).
        dim: "3d" or "2d" (the side view, a planar mesh in z = 0).
        params / params_edited: θ and θ'.
        source: build(θ) (or its side view).
        target: the intended shape build(θ') in the source's frame (for 2D: its side view, same frame).
        handle_ids (H,), handle_targets (H, 3): K_h and T_h.
        anchor_ids (A,), anchor_positions (A, 3): K_a and their (fixed) positions.
        moving_parts: names of the parts the edit moves; ``part_names[labels[i]]`` is vertex i's part.
        labels: (V,) part index per source vertex; part_names: the parts' names.
        region_radius: r for region handles and anchors.
        handle_rotations (H, 3), handle_pivots (H, 3), handle_radii (H,): the turn each handle carries
            (as :class:`apap_mi.edit.Edit`; None: no handle turns).
    """

    category: str
    seed: int
    edit_name: str
    dim: str
    params: object
    params_edited: object
    source: Mesh
    target: Mesh
    handle_ids: np.ndarray
    handle_targets: np.ndarray
    anchor_ids: np.ndarray
    anchor_positions: np.ndarray
    moving_parts: tuple[str, ...]
    labels: np.ndarray
    part_names: tuple[str, ...]
    region_radius: float = REGION_RADIUS
    handle_rotations: np.ndarray | None = None
    handle_pivots: np.ndarray | None = None
    handle_radii: np.ndarray | None = None

    @property
    def handle_id(self) -> int:
        return int(self.handle_ids[0])

    @property
    def anchor_id(self) -> int:
        return int(self.anchor_ids[0])

    def to_edit(self):
        """The edit as the deformation code takes it (:class:`apap_mi.edit.Edit`)."""
        from apap_mi.edit import Edit

        return Edit(self.handle_ids, self.handle_targets, self.anchor_ids, self.anchor_positions, self.region_radius,
                    handle_rotations=self.handle_rotations, handle_pivots=self.handle_pivots, handle_radii=self.handle_radii)

    def without_rotations(self) -> "SynthEdit":
        """The same edit with translation-only handles (the targets alone)."""
        return dataclasses.replace(self, handle_rotations=None, handle_pivots=None, handle_radii=None)

    def metadata(self) -> dict:
        return {
            "object_name": self.source.object_name,
            "category": self.category,
            "seed": int(self.seed),
            "edit": self.edit_name,
            "dim": self.dim,
            "theta": as_dict(self.params),
            "theta_edited": as_dict(self.params_edited),
            "moving_parts": list(self.moving_parts),
        }


def _nearest(V: np.ndarray, x: np.ndarray, allowed: np.ndarray | None = None) -> int:
    d = np.linalg.norm(V - x, axis=1)
    if allowed is not None:
        d = np.where(allowed, d, np.inf)
    return int(np.argmin(d))


def _handle_displacement(spec, params, edited) -> np.ndarray:
    """(3,) metres the handle's semantic point moves, with the anchor held fixed."""
    return (spec.handle(edited) - spec.anchor(edited)) - (spec.handle(params) - spec.anchor(params))


def edit_names(fam: Family, params, dim: str = "3d") -> list[str]:
    """Names of the family's edits for θ; for "2d" only those that move the handle in the side view."""
    _check_dim(dim)
    names = []
    size = _size_estimate(fam, params)
    for name, edited, spec in fam.edits_with_specs(params):
        if dim == "2d" and spec.turn is not None and not _about_z(spec.turn.axis(params)):
            continue  # a turn out of the view's plane (a twist about the neck) has no side view
        d = _handle_displacement(spec, params, edited)
        moved = np.linalg.norm(d[:2] if dim == "2d" else d) / size
        if moved >= MIN_DISPLACEMENT:
            names.append(name)
    return names


def _size_estimate(fam: Family, params) -> float:
    """Largest extent (metres) of the exact union, for scale-free thresholds, without remeshing."""
    from apap_mi.synth.primitives import union_arrays

    V, _ = union_arrays(fam.parts(params))
    return float(np.max(np.ptp(V, axis=0)))


def _check_dim(dim: str) -> None:
    if dim not in ("2d", "3d"):
        raise ValueError(f"dim must be '2d' or '3d', got {dim!r}")


def _about_z(axis: np.ndarray) -> bool:
    a = np.asarray(axis, dtype=np.float64)
    return bool(np.linalg.norm(a[:2]) <= 1e-12 * np.linalg.norm(a))


def make_edit(category: str | Family, seed: int, edit_name: str, dim: str = "3d",
              planar: PlanarConfig = PlanarConfig()) -> SynthEdit:
    """Build θ = sample(seed), the edit ``edit_name`` (θ -> θ'), its handle/anchor and target shape.

    Args:
        category: one of :data:`apap_mi.synth.CATEGORIES` or :data:`apap_mi.synth.catalog.ARTICULATED`'s
            names, or a :class:`Family` (e.g. one with fewer vertices).
        seed: the sample's seed.
        edit_name: one of ``[n for n, _ in family(category).edits(θ)]`` (see :func:`edit_names`).
        dim: "3d", or "2d" for the side view as a planar mesh with the edit projected into it.
        planar: how the 2D mesh is made (2D only).
    """
    return make_edits(category, seed, [edit_name], dim, planar)[0]


class _Source:
    """build(θ) of one sample, in its normalised frame, with its parts (shared by the edits of a sample)."""

    def __init__(self, fam: Family, seed: int):
        self.fam, self.seed = fam, seed
        self.params = fam.sample(seed)
        self.V, self.F, self.labels, parts = fam.build_raw(self.params)
        self.frame = unit_box(self.V, what=f"{fam.name} seed {seed}")
        self.mesh = fam.mesh_from_raw(self.V, self.F, self.labels, parts, self.frame)
        self.part_names = tuple(p.name for p in parts)

    def edit(self, name: str, edited, specs: list) -> SynthEdit:
        """The 3D edit θ -> ``edited``: one handle per spec, the anchors of all that no spec moves."""
        fam, params, V, frame = self.fam, self.params, self.V, self.frame
        part = np.asarray(self.part_names)[self.labels]
        moving = tuple(dict.fromkeys(n for s in specs for n in s.moving_parts))
        anchors = [np.atleast_2d(s.anchor(params)) for s in specs]
        anchors_edited = [np.atleast_2d(s.anchor(edited)) for s in specs]
        shift = anchors[0][0] - anchors_edited[0][0]  # keep the (first) semantic anchor in place
        Vt, Ft, Lt, parts_t = fam.build_raw(edited)
        target = fam.mesh_from_raw(Vt + shift, Ft, Lt, parts_t, frame)
        taken = np.zeros(len(V), dtype=bool)
        hid, ht, rotations, pivots, radii = [], [], [], [], []
        for spec in specs:
            h = _nearest(V, spec.handle(params), np.isin(part, spec.moving_parts) & ~taken)
            taken[h] = True
            offset = V[h] - spec.handle(params)
            if spec.turn is None:
                ht.append(frame.to_unit(spec.handle(edited) + shift + offset))
                rotations.append(np.zeros(3))
                pivots.append(np.full(3, np.nan))
                radii.append(0.0)
            else:  # the offset turns with the part; pivot and radius in the normalised frame
                omega = spec.turn.rotation(params, edited, spec.param)
                ht.append(frame.to_unit(spec.handle(edited) + shift + _rotation(omega) @ offset))
                rotations.append(omega)
                pivots.append(frame.to_unit(spec.turn.pivot(params)))
                radii.append(spec.turn.radius(params) * frame.scale)
            hid.append(h)
        aid = []
        points = np.concatenate(anchors)
        _, first = np.unique(points, axis=0, return_index=True)
        for point in points[np.sort(first)]:  # each semantic anchor once, in order
            a = _nearest(V, point, ~taken)
            if len(specs) > 1 and part[a] in moving:
                continue  # an anchor of one edit on what another moves (the foot a leg edit lifts)
            taken[a] = True
            aid.append(a)
        turns = any(s.turn is not None for s in specs)
        return SynthEdit(
            category=fam.name, seed=self.seed, edit_name=name, dim="3d", params=params, params_edited=edited,
            source=self.mesh, target=target, handle_ids=np.array(hid), handle_targets=np.array(ht),
            anchor_ids=np.array(aid), anchor_positions=self.mesh.V[aid], moving_parts=moving,
            labels=self.labels, part_names=self.part_names,
            handle_rotations=np.array(rotations) if turns else None, handle_pivots=np.array(pivots) if turns else None,
            handle_radii=np.array(radii) if turns else None,
        )


def _rotation(omega: np.ndarray) -> np.ndarray:
    from apap_mi.edit import rotation_matrix

    return rotation_matrix(omega)


def _family(category: str | Family) -> Family:
    return category if isinstance(category, Family) else family(category)


def make_edits(category: str | Family, seed: int, names: list[str] | None = None, dim: str = "3d",
               planar: PlanarConfig = PlanarConfig()) -> list[SynthEdit]:
    """:func:`make_edit` for several edits of one sample, building the source (and its side view) once.

    ``names`` defaults to every edit of the sample that shows in ``dim`` (:func:`edit_names`).
    """
    _check_dim(dim)
    fam = _family(category)
    params = fam.sample(seed)
    names = edit_names(fam, params, dim) if names is None else list(names)
    specs = [fam.edit_spec(params, n) for n in names]  # fails early on an unknown name
    source = _Source(fam, seed)
    view = planar_from_mesh(source.mesh, source.labels, planar) if dim == "2d" else None
    out = []
    for name, (edited, spec) in zip(names, specs):
        edit = source.edit(name, edited, [spec])
        out.append(edit if view is None else _planar_edit(edit, view, planar))
    return out


def make_combined_edit(category: str | Family, seed: int, names: list[str]) -> SynthEdit:
    """Several edits of one sample at once (3D): a handle per edit, θ' with every edit's change.

    The anchors are the edits' own, less those on a part that another of the edits moves. The
    edit is named after its parts (``"leg_forward+tail_up"``).
    """
    fam = _family(category)
    params = fam.sample(seed)
    found = [fam.edit_spec(params, n) for n in names]
    if len({s.param for _, s in found}) != len(found):
        raise ValueError(f"edits {names} change the same parameter twice")
    edited = dataclasses.replace(params, **{s.param: getattr(e, s.param) for e, s in found})
    return _Source(fam, seed).edit("+".join(names), edited, [s for _, s in found])


def planar_edit(edit: SynthEdit, config: PlanarConfig = PlanarConfig()) -> SynthEdit:
    """The side-view version of a 3D edit: 2D source and target meshes, the edit projected into the plane.

    The 2D handle is the outline vertex (on a moving part) nearest the projected 3D handle, its target
    the projected 3D target plus the same small offset; the anchor is the 2D vertex nearest the
    projected 3D anchor. The 2D target is the side view of the 3D target in the source view's frame.
    A turn about z keeps its rotation, its pivot projected and its radius scaled into the 2D frame.
    """
    if edit.dim != "3d":
        raise ValueError("planar_edit expects a 3D edit")
    return _planar_edit(edit, planar_from_mesh(edit.source, edit.labels, config), config)


def _planar_edit(edit: SynthEdit, view, config: PlanarConfig) -> SynthEdit:
    if len(edit.handle_ids) != 1:
        raise ValueError(f"edit '{edit.edit_name}' has {len(edit.handle_ids)} handles; side views take one")
    turn = edit.handle_rotations is not None and np.any(edit.handle_rotations != 0)
    if turn and not _about_z(edit.handle_rotations[0]):
        raise ValueError(f"edit '{edit.edit_name}' turns about {edit.handle_rotations[0].tolist()}, out of the side "
                         "view's plane: it has no 2D version (use edit_names(..., dim='2d'))")
    target_view = planar_from_mesh(edit.target, None, config, frame=view.frame)
    V2 = view.mesh.V
    h3 = edit.source.V[edit.handle_id]
    p_h, p_t = view.project(h3[None])[0], view.project(edit.handle_targets)[0]
    if np.linalg.norm(p_t - p_h) < MIN_DISPLACEMENT:
        raise ValueError(
            f"edit '{edit.edit_name}' of {edit.category} seed {edit.seed} moves its handle only along the "
            "view direction: it is invisible in the side view (use edit_names(..., dim='2d'))"
        )
    boundary = boundary_vertices(view.mesh.F, len(V2))
    moving = boundary & np.isin(np.asarray(edit.part_names)[view.labels], edit.moving_parts)
    h = _nearest(V2, p_h, moving if moving.any() else boundary)
    if turn:
        target = p_t + _rotation(edit.handle_rotations[0]) @ (V2[h] - p_h)
        rotation = dict(handle_rotations=edit.handle_rotations.copy(), handle_pivots=view.project(edit.handle_pivots),
                        handle_radii=edit.handle_radii * view.frame.scale)
    else:
        target = p_t + (V2[h] - p_h)
        rotation = {}
    free = np.arange(len(V2)) != h
    aid = []
    for p_a in view.project(edit.anchor_positions):
        a = _nearest(V2, p_a, free)
        free[a] = False
        aid.append(a)
    return dataclasses.replace(
        edit, dim="2d", source=view.mesh, target=target_view.mesh, handle_ids=np.array([h]),
        handle_targets=target[None], anchor_ids=np.array(aid), anchor_positions=V2[aid], labels=view.labels,
        **rotation,
    )
