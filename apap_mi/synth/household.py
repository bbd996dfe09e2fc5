"""Household families built around a vertical axis: floor lamp, mug, bottle, vase (metres, on y = 0).

Round objects are solids of revolution about the y axis; a mug's handle lies in the xy plane, on +x,
so the side view shows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apap_mi.synth.family import EditSpec, Family, param
from apap_mi.synth.furniture import METALS, _p, _shade
from apap_mi.synth.primitives import Part, cylinder, revolve, torus

SHADES = ((0.93, 0.88, 0.74), (0.85, 0.35, 0.25), (0.35, 0.55, 0.5), (0.95, 0.95, 0.92))
CERAMICS = ((0.92, 0.9, 0.85), (0.25, 0.4, 0.65), (0.8, 0.3, 0.25), (0.3, 0.3, 0.32))
GLASS = ((0.2, 0.45, 0.25), (0.45, 0.28, 0.12), (0.55, 0.7, 0.8), (0.7, 0.7, 0.72))
CAPS = ((0.85, 0.75, 0.3), (0.8, 0.15, 0.15), (0.15, 0.2, 0.5), (0.95, 0.95, 0.95))


def _ease(t: np.ndarray) -> np.ndarray:
    """Smooth step 0 -> 1 with zero slope at both ends (shoulders, vase bellies)."""
    return 0.5 - 0.5 * np.cos(np.pi * t)


# ----------------------------------------------------------------------------------------------
# Floor lamp: a disc base, a pole and a conical shade.


@dataclass(frozen=True)
class FloorLampParams:
    base_radius: float = param(0.15, 0.11, 0.2, "radius of the disc base")
    base_height: float = param(0.035, 0.025, 0.05, "thickness of the base")
    pole_radius: float = param(0.015, 0.012, 0.02, "radius of the pole")
    pole_length: float = param(1.3, 1.0, 1.55, "from the base's top to the shade's bottom")
    shade_bottom: float = param(0.2, 0.15, 0.25, "radius of the shade's bottom opening")
    shade_top: float = param(0.11, 0.07, 0.14, "radius of the shade's top")
    shade_height: float = param(0.25, 0.18, 0.32, "height of the shade")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def floor_lamp_parts(p: FloorLampParams) -> list[Part]:
    metal = METALS[p.palette]
    y_shade = p.base_height + p.pole_length
    return [
        Part("base", cylinder(0.0, 0.0, 0.0, p.base_height, p.base_radius), metal),
        Part("pole", cylinder(0.0, 0.0, 0.5 * p.base_height, y_shade + 0.03, p.pole_radius), _shade(metal, 1.3)),
        Part("shade", cylinder(0.0, 0.0, y_shade, y_shade + p.shade_height, p.shade_bottom, p.shade_top), SHADES[p.palette]),
    ]


def _lamp_shade_top(p: FloorLampParams) -> np.ndarray:
    return _p(-p.shade_top, p.base_height + p.pole_length + p.shade_height, 0.0)


def _lamp_shade_rim(p: FloorLampParams) -> np.ndarray:
    return _p(-p.shade_bottom, p.base_height + p.pole_length, 0.0)


def _lamp_base(p: FloorLampParams) -> np.ndarray:
    return _p(p.base_radius, 0.0, 0.0)


def _lamp_shade_centre(p: FloorLampParams) -> np.ndarray:
    return _p(0.0, p.base_height + p.pole_length + p.shade_height, 0.0)


FLOOR_LAMP = Family(
    name="floor_lamp",
    object_name="floor lamp",
    params_type=FloorLampParams,
    parts=floor_lamp_parts,
    edit_specs=(
        EditSpec("pole_length", "pole_longer", "pole_shorter", _lamp_shade_top, _lamp_base, ("shade",), factor=1.2),
        EditSpec("shade_bottom", "shade_wider", "shade_narrower", _lamp_shade_rim, _lamp_shade_centre, ("shade",), factor=1.25),
        EditSpec("shade_height", "shade_taller", "shade_shorter", _lamp_shade_top, _lamp_base, ("shade",), factor=1.25),
    ),
    max_edge=lambda p: 2 * np.pi * p.pole_radius / 9,
)


# ----------------------------------------------------------------------------------------------
# Mug: a hollow cylinder with a bottom, and a ring handle on +x.


@dataclass(frozen=True)
class MugParams:
    radius: float = param(0.042, 0.034, 0.052, "outer radius of the body")
    height: float = param(0.1, 0.08, 0.125, "height of the body")
    wall: float = param(0.005, 0.004, 0.007, "wall thickness")
    bottom: float = param(0.008, 0.006, 0.012, "thickness of the bottom")
    handle_radius: float = param(0.026, 0.02, 0.03, "radius of the handle's centre line")
    handle_thickness: float = param(0.0065, 0.005, 0.008, "radius of the handle's tube")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def _mug_handle(p: MugParams) -> tuple[float, float, float]:
    """(x, y) of the handle ring's centre and its centre-line radius (kept inside the body's height)."""
    a = min(p.handle_radius, 0.5 * p.height - p.handle_thickness - 0.006)
    return p.radius - 0.15 * a, 0.52 * p.height, a


def mug_parts(p: MugParams) -> list[Part]:
    color = CERAMICS[p.palette]
    R, H = p.radius, p.height
    r_in = R - p.wall
    # Profile of the cup (radius, height), counter-clockwise: outside, rim, inside, inner bottom.
    profile = np.array([[0.0, 0.0], [R, 0.0], [R, H], [r_in, H], [r_in, p.bottom], [0.0, p.bottom]])
    cup = revolve(profile)
    xc, yc, a = _mug_handle(p)
    # The ring's inner half would show inside the cup: remove what lies in the cavity. The cutter
    # reaches a third into the wall, so the cut never coincides with the inner wall's surface.
    cavity = cylinder(0.0, 0.0, p.bottom, H + 0.01, r_in + p.wall / 3)
    handle = torus([xc, yc, 0.0], a, p.handle_thickness, plane="xy") - cavity
    return [Part("body", cup, color), Part("handle", handle, _shade(color, 0.85))]


def _mug_rim(p: MugParams) -> np.ndarray:
    return _p(-p.radius, p.height, 0.0)


def _mug_bottom(p: MugParams) -> np.ndarray:
    return _p(0.0, 0.0, 0.0)


def _mug_handle_out(p: MugParams) -> np.ndarray:
    xc, yc, a = _mug_handle(p)
    return _p(xc + a + p.handle_thickness, yc, 0.0)


MUG = Family(
    name="mug",
    object_name="mug",
    params_type=MugParams,
    parts=mug_parts,
    edit_specs=(
        EditSpec("radius", "wider", "narrower", _mug_rim, _mug_bottom, ("body",), factor=1.2),
        EditSpec("height", "taller", "shorter", _mug_rim, _mug_bottom, ("body",), factor=1.2),
        EditSpec("handle_radius", "handle_larger", "handle_smaller", _mug_handle_out, _mug_bottom, ("handle",), factor=1.2),
    ),
    max_edge=lambda p: 2 * np.pi * p.handle_thickness / 8,
)


# ----------------------------------------------------------------------------------------------
# Bottle: a revolved body with a smooth shoulder, a neck and a cap.


@dataclass(frozen=True)
class BottleParams:
    body_radius: float = param(0.038, 0.028, 0.05, "radius of the body")
    body_height: float = param(0.16, 0.11, 0.22, "height of the straight body")
    shoulder: float = param(0.045, 0.03, 0.06, "height of the shoulder")
    neck_radius: float = param(0.013, 0.01, 0.016, "radius of the neck")
    neck_height: float = param(0.05, 0.03, 0.07, "height of the neck above the shoulder")
    cap_height: float = param(0.02, 0.015, 0.025, "height of the cap")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def _bottle_top(p: BottleParams) -> float:
    return p.body_height + p.shoulder + p.neck_height


def bottle_parts(p: BottleParams) -> list[Part]:
    R, rn, bevel = p.body_radius, p.neck_radius, 0.15 * p.body_radius
    t = np.linspace(0.0, 1.0, 17)[1:-1]
    shoulder = np.column_stack([R + (rn - R) * _ease(t), p.body_height + p.shoulder * t])
    top = _bottle_top(p)
    profile = np.vstack([
        [[0.0, 0.0], [R - bevel, 0.0], [R, bevel], [R, p.body_height]],
        shoulder,
        [[rn, p.body_height + p.shoulder], [rn, top], [0.0, top]],
    ])
    cap = cylinder(0.0, 0.0, top - 0.6 * p.cap_height, top + 0.4 * p.cap_height, rn + 0.0025)
    return [Part("body", revolve(profile), GLASS[p.palette]), Part("cap", cap, CAPS[p.palette])]


def _bottle_cap(p: BottleParams) -> np.ndarray:
    return _p(-(p.neck_radius + 0.0025), _bottle_top(p) + 0.4 * p.cap_height, 0.0)


def _bottle_side(p: BottleParams) -> np.ndarray:
    return _p(-p.body_radius, 0.5 * p.body_height, 0.0)


BOTTLE = Family(
    name="bottle",
    object_name="bottle",
    params_type=BottleParams,
    parts=bottle_parts,
    edit_specs=(
        EditSpec("body_height", "taller", "shorter", _bottle_cap, _mug_bottom, ("cap",), factor=1.25),
        EditSpec("neck_height", "neck_longer", "neck_shorter", _bottle_cap, _mug_bottom, ("cap",), factor=1.4),
        EditSpec("body_radius", "wider", "narrower", _bottle_side, _mug_bottom, ("body",), factor=1.25),
    ),
    max_edge=lambda p: 2 * np.pi * p.neck_radius / 10,
)


# ----------------------------------------------------------------------------------------------
# Vase: a revolved, open-topped vessel with a belly and a flared lip.


@dataclass(frozen=True)
class VaseParams:
    height: float = param(0.3, 0.2, 0.45, "height")
    foot_radius: float = param(0.05, 0.035, 0.07, "radius at the foot")
    belly_radius: float = param(0.09, 0.06, 0.12, "largest radius")
    belly_height: float = param(0.4, 0.3, 0.55, "height of the belly as a fraction of the height")
    neck_radius: float = param(0.04, 0.025, 0.055, "narrowest radius, below the lip")
    lip_radius: float = param(0.055, 0.035, 0.075, "radius at the lip")
    wall: float = param(0.006, 0.005, 0.009, "wall thickness")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def _vase_outline(p: VaseParams, n: int = 40) -> np.ndarray:
    """(n, 2) outer (radius, height) from the foot to the lip through belly and neck."""
    keys_y = np.array([0.0, p.belly_height * p.height, 0.85 * p.height, p.height])
    keys_r = np.array([p.foot_radius, p.belly_radius, p.neck_radius, p.lip_radius])
    y = np.linspace(0.0, p.height, n)
    seg = np.clip(np.searchsorted(keys_y, y, side="right") - 1, 0, 2)
    t = (y - keys_y[seg]) / (keys_y[seg + 1] - keys_y[seg])
    r = keys_r[seg] + (keys_r[seg + 1] - keys_r[seg]) * _ease(t)
    return np.column_stack([r, y])


def vase_parts(p: VaseParams) -> list[Part]:
    outer = _vase_outline(p)
    inner = outer.copy()
    inner[:, 0] -= p.wall
    floor = 2 * p.wall
    inner = inner[inner[:, 1] >= floor]
    profile = np.vstack([[[0.0, 0.0]], outer, inner[::-1], [[0.0, floor]]])
    return [Part("body", revolve(profile), CERAMICS[p.palette])]


VASE = Family(
    name="vase",
    object_name="vase",
    params_type=VaseParams,
    parts=vase_parts,
    edit_specs=(
        EditSpec("height", "taller", "shorter", lambda p: _p(-p.lip_radius, p.height, 0.0), _mug_bottom, ("body",), factor=1.25),
        EditSpec(
            "belly_radius", "belly_wider", "belly_narrower",
            lambda p: _p(-p.belly_radius, p.belly_height * p.height, 0.0), _mug_bottom, ("body",), factor=1.2,
        ),
    ),
)
