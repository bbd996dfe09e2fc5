"""Edits with known plausible answers: source build(θ), handle and anchor, intended target build(θ').

The handle is the vertex of build(θ), on the part that moves, nearest the edit's semantic point
(a corner of the table top); its target is where that semantic point lies in build(θ') plus the
vertex's small offset from it. The intended shape build(θ') is translated so the semantic anchor
stays put, and expressed in the SOURCE's normalised frame: normalising it on its own would rescale
the very change the edit asks for.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from apap_mi.geometry.mesh import Mesh, unit_box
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

    @property
    def handle_id(self) -> int:
        return int(self.handle_ids[0])

    @property
    def anchor_id(self) -> int:
        return int(self.anchor_ids[0])

    def to_edit(self):
        """The edit as the deformation code takes it (:class:`apap_mi.edit.Edit`)."""
        from apap_mi.edit import Edit

        return Edit(self.handle_ids, self.handle_targets, self.anchor_ids, self.anchor_positions, self.region_radius)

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


def make_edit(category: str, seed: int, edit_name: str, dim: str = "3d",
              planar: PlanarConfig = PlanarConfig()) -> SynthEdit:
    """Build θ = sample(seed), the edit ``edit_name`` (θ -> θ'), its handle/anchor and target shape.

    Args:
        category: one of :data:`apap_mi.synth.CATEGORIES`.
        seed: the sample's seed.
        edit_name: one of ``[n for n, _ in family(category).edits(θ)]`` (see :func:`edit_names`).
        dim: "3d", or "2d" for the side view as a planar mesh with the edit projected into it.
        planar: how the 2D mesh is made (2D only).
    """
    return make_edits(category, seed, [edit_name], dim, planar)[0]


def make_edits(category: str, seed: int, names: list[str] | None = None, dim: str = "3d",
               planar: PlanarConfig = PlanarConfig()) -> list[SynthEdit]:
    """:func:`make_edit` for several edits of one sample, building the source (and its side view) once.

    ``names`` defaults to every edit of the sample that shows in ``dim`` (:func:`edit_names`).
    """
    _check_dim(dim)
    fam = family(category)
    params = fam.sample(seed)
    names = edit_names(fam, params, dim) if names is None else list(names)
    specs = [fam.edit_spec(params, n) for n in names]  # fails early on an unknown name
    V, F, L, parts = fam.build_raw(params)
    frame = unit_box(V, what=f"{category} seed {seed}")
    source = fam.mesh_from_raw(V, F, L, parts, frame)
    part_names = tuple(p.name for p in parts)
    view = planar_from_mesh(source, L, planar) if dim == "2d" else None
    out = []
    for name, (edited, spec) in zip(names, specs):
        shift = spec.anchor(params) - spec.anchor(edited)  # keep the semantic anchor in place
        Vt, Ft, Lt, parts_t = fam.build_raw(edited)
        target = fam.mesh_from_raw(Vt + shift, Ft, Lt, parts_t, frame)
        on_moving = np.isin(np.asarray(part_names)[L], spec.moving_parts)
        h = _nearest(V, spec.handle(params), on_moving)
        h_target = frame.to_unit(spec.handle(edited) + shift + (V[h] - spec.handle(params)))
        a = _nearest(V, spec.anchor(params), np.arange(len(V)) != h)
        edit = SynthEdit(
            category=category, seed=seed, edit_name=name, dim="3d", params=params, params_edited=edited,
            source=source, target=target, handle_ids=np.array([h]), handle_targets=h_target[None],
            anchor_ids=np.array([a]), anchor_positions=source.V[a][None], moving_parts=spec.moving_parts,
            labels=L, part_names=part_names,
        )
        out.append(edit if view is None else _planar_edit(edit, view, planar))
    return out


def planar_edit(edit: SynthEdit, config: PlanarConfig = PlanarConfig()) -> SynthEdit:
    """The side-view version of a 3D edit: 2D source and target meshes, the edit projected into the plane.

    The 2D handle is the outline vertex (on a moving part) nearest the projected 3D handle, its target
    the projected 3D target plus the same small offset; the anchor is the 2D vertex nearest the
    projected 3D anchor. The 2D target is the side view of the 3D target in the source view's frame.
    """
    if edit.dim != "3d":
        raise ValueError("planar_edit expects a 3D edit")
    return _planar_edit(edit, planar_from_mesh(edit.source, edit.labels, config), config)


def _boundary_vertices(F: np.ndarray, n: int) -> np.ndarray:
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(E, axis=0, return_counts=True)
    boundary = np.zeros(n, dtype=bool)
    boundary[uniq[counts == 1].ravel()] = True
    return boundary


def _planar_edit(edit: SynthEdit, view, config: PlanarConfig) -> SynthEdit:
    target_view = planar_from_mesh(edit.target, None, config, frame=view.frame)
    V2 = view.mesh.V
    h3 = edit.source.V[edit.handle_id]
    p_h, p_t = view.project(h3[None])[0], view.project(edit.handle_targets)[0]
    if np.linalg.norm(p_t - p_h) < MIN_DISPLACEMENT:
        raise ValueError(
            f"edit '{edit.edit_name}' of {edit.category} seed {edit.seed} moves its handle only along the "
            "view direction: it is invisible in the side view (use edit_names(..., dim='2d'))"
        )
    boundary = _boundary_vertices(view.mesh.F, len(V2))
    moving = boundary & np.isin(np.asarray(edit.part_names)[view.labels], edit.moving_parts)
    h = _nearest(V2, p_h, moving if moving.any() else boundary)
    target = p_t + (V2[h] - p_h)
    p_a = view.project(edit.anchor_positions)[0]
    a = _nearest(V2, p_a, np.arange(len(V2)) != h)
    return dataclasses.replace(
        edit, dim="2d", source=view.mesh, target=target_view.mesh, handle_ids=np.array([h]),
        handle_targets=target[None], anchor_ids=np.array([a]), anchor_positions=V2[a][None], labels=view.labels,
    )
