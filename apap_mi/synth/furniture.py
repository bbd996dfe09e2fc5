"""Furniture families: table, chair, stool, bookshelf, sofa (metres, standing on y = 0).

Each object is oriented so that its informative side view lies in the xy plane (a table and a sofa
show their front, a chair its profile with the back at -x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apap_mi.synth.family import EditSpec, Family, param
from apap_mi.synth.primitives import Part, box, cylinder, torus

WOODS = ((0.55, 0.36, 0.2), (0.72, 0.55, 0.36), (0.36, 0.22, 0.13), (0.82, 0.74, 0.6))
METALS = ((0.2, 0.2, 0.22), (0.6, 0.62, 0.65), (0.75, 0.6, 0.3), (0.12, 0.14, 0.2))
FABRICS = ((0.3, 0.42, 0.6), (0.55, 0.22, 0.2), (0.45, 0.5, 0.38), (0.62, 0.6, 0.56))


def _shade(c, f: float) -> tuple[float, float, float]:
    """A lighter (f > 1) or darker (f < 1) variant of colour ``c``, so neighbouring parts stay distinct."""
    return tuple(float(np.clip(x * f, 0.0, 1.0)) for x in c)


def _p(*xyz) -> np.ndarray:
    return np.asarray(xyz, dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# Table: a rectangular top on four square legs; the front (x, y) is the side view.


@dataclass(frozen=True)
class TableParams:
    width: float = param(1.2, 0.8, 1.8, "length of the top along x")
    depth: float = param(0.75, 0.5, 1.0, "depth of the top along z")
    height: float = param(0.75, 0.55, 1.05, "floor to the top surface")
    top_thickness: float = param(0.045, 0.03, 0.07, "thickness of the top")
    leg_thickness: float = param(0.06, 0.04, 0.09, "side of the square legs")
    leg_inset: float = param(0.05, 0.01, 0.12, "from the top's edge to the legs (never flush: see CHAIR_OVERHANG)")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def _table_leg_x(p: TableParams) -> float:
    return 0.5 * p.width - p.leg_inset - 0.5 * p.leg_thickness


def _table_leg_z(p: TableParams) -> float:
    return 0.5 * p.depth - min(p.leg_inset, 0.2 * p.depth) - 0.5 * p.leg_thickness


def table_parts(p: TableParams) -> list[Part]:
    wood = WOODS[p.palette]
    top = box([-p.width / 2, p.height - p.top_thickness, -p.depth / 2], [p.width / 2, p.height, p.depth / 2])
    parts = [Part("top", top, wood)]
    lx, lz, t = _table_leg_x(p), _table_leg_z(p), p.leg_thickness / 2
    y_top = p.height - 0.5 * p.top_thickness  # legs end inside the top: overlapping, never just touching
    for sx in (-1, 1):
        for sz in (-1, 1):
            leg = box([sx * lx - t, 0.0, sz * lz - t], [sx * lx + t, y_top, sz * lz + t])
            parts.append(Part("leg", leg, _shade(wood, 0.8)))
    return parts


def _table_corner(p: TableParams) -> np.ndarray:
    return _p(p.width / 2, p.height, p.depth / 2)


def _table_left_foot(p: TableParams) -> np.ndarray:
    return _p(-_table_leg_x(p), 0.0, _table_leg_z(p))


TABLE = Family(
    name="table",
    object_name="table",
    params_type=TableParams,
    parts=table_parts,
    edit_specs=(
        EditSpec("height", "taller", "shorter", _table_corner, _table_left_foot, ("top",)),
        EditSpec("width", "wider", "narrower", _table_corner, _table_left_foot, ("top",)),
        EditSpec("depth", "deeper", "shallower", lambda p: _table_corner(p) * [1, 1, -1], _table_left_foot, ("top",)),
        EditSpec(  # legs keep their outer faces (the inset) and grow inwards
            "leg_thickness", "thicker_legs", "thinner_legs",
            lambda p: _p(_table_leg_x(p) - p.leg_thickness / 2, 0.3 * p.height, _table_leg_z(p)),
            lambda p: _p(0.0, p.height - p.top_thickness, 0.0), ("leg",), factor=1.4,
        ),
    ),
)


# ----------------------------------------------------------------------------------------------
# Chair: seat on four legs, the back legs rise to carry a backrest panel. Profile in (x, y), back at -x.


@dataclass(frozen=True)
class ChairParams:
    seat_depth: float = param(0.45, 0.38, 0.55, "seat depth along x (the profile)")
    seat_width: float = param(0.45, 0.38, 0.55, "seat width along z")
    seat_height: float = param(0.45, 0.38, 0.52, "floor to the seat's top surface")
    seat_thickness: float = param(0.04, 0.03, 0.06, "seat thickness")
    leg_thickness: float = param(0.04, 0.03, 0.05, "side of the square legs")
    back_height: float = param(0.45, 0.3, 0.55, "from the seat's top to the top of the back")
    back_panel: float = param(0.2, 0.12, 0.25, "height of the backrest panel")
    back_thickness: float = param(0.03, 0.02, 0.04, "thickness of the backrest panel")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


CHAIR_OVERHANG = 0.004
"""The seat overhangs the legs by this much (metres): no leg face is coplanar with a seat face, whose
union would leave zero-area slivers that the remesher handles badly."""


def chair_parts(p: ChairParams) -> list[Part]:
    wood = WOODS[p.palette]
    fabric = FABRICS[p.palette]
    dx, dz, t = p.seat_depth / 2, p.seat_width / 2, p.leg_thickness
    seat = box([-dx, p.seat_height - p.seat_thickness, -dz], [dx, p.seat_height, dz])
    parts = [Part("seat", seat, fabric)]
    y_in_seat = p.seat_height - 0.5 * p.seat_thickness
    top = p.seat_height + p.back_height
    ex, ez = dx - CHAIR_OVERHANG, dz - CHAIR_OVERHANG  # outer faces of the legs
    for sz in (-1, 1):
        z0, z1 = (ez - t, ez) if sz > 0 else (-ez, -ez + t)
        parts.append(Part("leg", box([ex - t, 0.0, z0], [ex, y_in_seat, z1]), wood))
        parts.append(Part("back_leg", box([-ex, 0.0, z0], [-ex + t, top, z1]), wood))
    panel_h = min(p.back_panel, p.back_height - 0.05)
    x0 = -ex + 0.5 * (t - p.back_thickness)
    panel = box([x0, top - panel_h, -ez + 0.5 * t], [x0 + p.back_thickness, top - 0.01, ez - 0.5 * t])
    parts.append(Part("back", panel, _shade(wood, 1.25)))
    return parts


def _chair_back_top(p: ChairParams) -> np.ndarray:
    return _p(-p.seat_depth / 2 + CHAIR_OVERHANG, p.seat_height + p.back_height, p.seat_width / 2 - CHAIR_OVERHANG)


def _chair_seat_front(p: ChairParams) -> np.ndarray:
    return _p(p.seat_depth / 2, p.seat_height, p.seat_width / 2)


def _chair_front_foot(p: ChairParams) -> np.ndarray:
    c = CHAIR_OVERHANG + p.leg_thickness / 2
    return _p(p.seat_depth / 2 - c, 0.0, p.seat_width / 2 - c)


def _chair_back_foot(p: ChairParams) -> np.ndarray:
    c = CHAIR_OVERHANG + p.leg_thickness / 2
    return _p(-p.seat_depth / 2 + c, 0.0, p.seat_width / 2 - c)


CHAIR = Family(
    name="chair",
    object_name="chair",
    params_type=ChairParams,
    parts=chair_parts,
    edit_specs=(
        EditSpec("back_height", "back_higher", "back_lower", _chair_back_top, _chair_front_foot, ("back_leg", "back")),
        EditSpec("seat_height", "seat_higher", "seat_lower", _chair_seat_front, _chair_front_foot, ("seat",), factor=1.2),
        EditSpec("seat_depth", "seat_deeper", "seat_shallower", _chair_seat_front, _chair_back_foot, ("seat",), factor=1.25),
        EditSpec("seat_width", "seat_wider", "seat_narrower", lambda p: _chair_seat_front(p) * [1, 1, -1],
                 _chair_back_foot, ("seat",), factor=1.25),
    ),
)


# ----------------------------------------------------------------------------------------------
# Stool: a round seat on three or four round legs joined by a foot ring.


@dataclass(frozen=True)
class StoolParams:
    seat_radius: float = param(0.18, 0.14, 0.22, "radius of the round seat")
    seat_thickness: float = param(0.04, 0.03, 0.06, "seat thickness")
    height: float = param(0.6, 0.42, 0.8, "floor to the seat's top surface")
    leg_radius: float = param(0.016, 0.013, 0.022, "radius of the legs")
    leg_spread: float = param(0.75, 0.6, 0.85, "distance of the legs from the axis, as a fraction of the seat radius")
    ring_height: float = param(0.3, 0.2, 0.45, "height of the foot ring, as a fraction of the height")
    n_legs: int = param(4, 3, 4, "number of legs", integer=True)
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


STOOL_RING = 0.8
"""Tube radius of the foot ring, relative to the legs' radius."""


def stool_parts(p: StoolParams) -> list[Part]:
    seat_col, leg_col = WOODS[p.palette], METALS[p.palette]
    seat = cylinder(0.0, 0.0, p.height - p.seat_thickness, p.height, p.seat_radius)
    parts = [Part("seat", seat, seat_col)]
    r = p.leg_spread * p.seat_radius
    for k in range(p.n_legs):
        a = 2 * np.pi * k / p.n_legs  # leg 0 on +x, in the side view's outline
        parts.append(Part("leg", cylinder(r * np.cos(a), r * np.sin(a), 0.0, p.height - 0.5 * p.seat_thickness, p.leg_radius), leg_col))
    # a tube thinner than the legs: equal radii would make ring and legs touch tangentially
    ring = torus([0.0, p.ring_height * p.height, 0.0], r, STOOL_RING * p.leg_radius, plane="xz")
    parts.append(Part("ring", ring, _shade(leg_col, 1.2)))
    return parts


def _stool_rim(p: StoolParams) -> np.ndarray:
    return _p(-p.seat_radius, p.height, 0.0)


def _stool_foot(p: StoolParams) -> np.ndarray:
    return _p(p.leg_spread * p.seat_radius, 0.0, 0.0)


def _stool_seat_centre(p: StoolParams) -> np.ndarray:
    return _p(0.0, p.height - p.seat_thickness, 0.0)


STOOL = Family(
    name="stool",
    object_name="stool",
    params_type=StoolParams,
    parts=stool_parts,
    edit_specs=(
        EditSpec("height", "taller", "shorter", _stool_rim, _stool_foot, ("seat",)),
        EditSpec("seat_radius", "seat_wider", "seat_narrower", _stool_rim, _stool_seat_centre, ("seat",), factor=1.2),
    ),
    max_edge=lambda p: 2 * np.pi * STOOL_RING * p.leg_radius / 7,
)


# ----------------------------------------------------------------------------------------------
# Bookshelf: two sides, top, bottom and evenly spaced shelves, open at the back; front view in (x, y).


@dataclass(frozen=True)
class BookshelfParams:
    width: float = param(0.9, 0.6, 1.2, "outer width along x")
    height: float = param(1.4, 0.8, 1.9, "outer height")
    depth: float = param(0.32, 0.25, 0.4, "depth along z")
    board: float = param(0.028, 0.022, 0.035, "board thickness")
    plinth: float = param(0.06, 0.03, 0.1, "height of the bottom board above the floor")
    n_shelves: int = param(3, 2, 5, "number of inner shelves", integer=True)
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def bookshelf_parts(p: BookshelfParams) -> list[Part]:
    wood = WOODS[p.palette]
    hw, hd, b = p.width / 2, p.depth / 2, p.board
    e = 0.5 * b  # shelves reach half a board into the sides so the union overlaps
    parts = [
        Part("side", box([-hw, 0.0, -hd], [-hw + b, p.height, hd]), wood),
        Part("side", box([hw - b, 0.0, -hd], [hw, p.height, hd]), wood),
        Part("top", box([-hw + e, p.height - b, -hd], [hw - e, p.height, hd]), _shade(wood, 1.15)),
        Part("shelf", box([-hw + e, p.plinth, -hd], [hw - e, p.plinth + b, hd]), _shade(wood, 1.15)),
    ]
    gap = (p.height - b - p.plinth - b) / (p.n_shelves + 1)
    for k in range(1, p.n_shelves + 1):
        y = p.plinth + b + k * gap - 0.5 * b
        parts.append(Part("shelf", box([-hw + e, y, -hd + 0.02], [hw - e, y + b, hd]), _shade(wood, 1.15)))
    return parts


def _shelf_top_corner(p: BookshelfParams) -> np.ndarray:
    return _p(p.width / 2, p.height, p.depth / 2)


def _shelf_left_foot(p: BookshelfParams) -> np.ndarray:
    return _p(-p.width / 2, 0.0, p.depth / 2)


BOOKSHELF = Family(
    name="bookshelf",
    object_name="bookshelf",
    params_type=BookshelfParams,
    parts=bookshelf_parts,
    edit_specs=(
        EditSpec("height", "taller", "shorter", _shelf_top_corner, _shelf_left_foot, ("side", "top")),
        EditSpec("width", "wider", "narrower", _shelf_top_corner, _shelf_left_foot, ("side", "top")),
    ),
    n_vertices=9000,
)


# ----------------------------------------------------------------------------------------------
# Sofa: a base with a seat cushion, a back and two arms on four round feet; front view in (x, y).


@dataclass(frozen=True)
class SofaParams:
    width: float = param(1.8, 1.3, 2.3, "outer width along x")
    depth: float = param(0.85, 0.75, 1.0, "outer depth along z")
    seat_height: float = param(0.43, 0.38, 0.5, "floor to the cushion's top surface")
    cushion: float = param(0.12, 0.08, 0.16, "cushion thickness")
    foot_height: float = param(0.07, 0.04, 0.12, "height of the feet")
    foot_size: float = param(0.06, 0.045, 0.08, "side of the square feet")
    arm_width: float = param(0.16, 0.1, 0.24, "width of each arm")
    arm_height: float = param(0.2, 0.12, 0.3, "arm height above the seat")
    back_height: float = param(0.42, 0.3, 0.55, "back height above the seat")
    back_thickness: float = param(0.2, 0.14, 0.26, "thickness of the back")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def sofa_parts(p: SofaParams) -> list[Part]:
    fabric = FABRICS[p.palette]
    hw, hd, fh = p.width / 2, p.depth / 2, p.foot_height
    y_base = p.seat_height - p.cushion
    parts = [
        Part("base", box([-hw, fh, -hd], [hw, y_base, hd]), _shade(fabric, 0.8)),
        Part("cushion", box([-hw + p.arm_width - 0.01, y_base - 0.01, -hd + p.back_thickness - 0.01],
                            [hw - p.arm_width + 0.01, p.seat_height, hd - 0.02]), _shade(fabric, 1.2)),
        Part("back", box([-hw, fh, -hd], [hw, p.seat_height + p.back_height, -hd + p.back_thickness]), fabric),
    ]
    for sx in (-1, 1):
        x0, x1 = (hw - p.arm_width, hw) if sx > 0 else (-hw, -hw + p.arm_width)
        parts.append(Part("arm", box([x0, fh, -hd], [x1, p.seat_height + p.arm_height, hd]), fabric))
    r = p.foot_size / 2  # square feet: blocks keep their shape at the sofa's coarse edge length
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (hw - 2 * r), sz * (hd - 2 * r)
            parts.append(Part("foot", box([x - r, 0.0, z - r], [x + r, fh + 0.02, z + r]), WOODS[2]))
    return parts


def _sofa_arm_corner(p: SofaParams) -> np.ndarray:
    return _p(p.width / 2, p.seat_height + p.arm_height, p.depth / 2)


def _sofa_back_corner(p: SofaParams) -> np.ndarray:
    return _p(p.width / 2, p.seat_height + p.back_height, -p.depth / 2 + p.back_thickness)


def _sofa_left_foot(p: SofaParams) -> np.ndarray:
    return _p(-(p.width / 2 - p.foot_size), 0.0, p.depth / 2 - p.foot_size)


SOFA = Family(
    name="sofa",
    object_name="sofa",
    params_type=SofaParams,
    parts=sofa_parts,
    edit_specs=(
        EditSpec("width", "wider", "narrower", _sofa_arm_corner, _sofa_left_foot, ("arm",), factor=1.25),
        EditSpec("back_height", "back_higher", "back_lower", _sofa_back_corner, _sofa_left_foot, ("back",)),
        EditSpec("arm_height", "arms_higher", "arms_lower", _sofa_arm_corner, _sofa_left_foot, ("arm",)),
    ),
    n_vertices=8000,
)
