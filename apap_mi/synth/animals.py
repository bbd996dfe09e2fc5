"""Articulated families: a toy quadruped whose edits turn parts about joints (metres, on y = 0).

Its edits are articulations and bends, each a change of one angle θ -> θ' whose plausible answer is
build(θ'): a leg swung about its hip, the neck raised about the shoulder, the head turned about the
neck's axis (a twist), the tail curled by up to 90° (a bend). Each carries the rotation it makes
(:class:`~apap_mi.synth.family.Turn`), so an edit can give the handle that rotation
(``init='transforms'``) as well as its target. The body is along x with the head at +x; the side
view (xy) shows the legs, neck and tail.

These families are not in :data:`apap_mi.synth.CATEGORIES` (the benchmark's and the embedded prior's
categories): :data:`apap_mi.synth.catalog.ARTICULATED` lists them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apap_mi.synth.family import EditSpec, Family, Turn, param
from apap_mi.synth.furniture import _p, _shade
from apap_mi.synth.primitives import Part, bar, ellipsoid, union

FURS = ((0.78, 0.56, 0.34), (0.35, 0.33, 0.32), (0.9, 0.86, 0.78), (0.62, 0.42, 0.3))

TAIL_SEGMENTS = 10
"""The tail is a chain of this many capsules along its curve."""

Z = np.array([0.0, 0.0, 1.0])

HEAD_BEND = 1.05
"""Angle (radians) between the neck's axis and the head's forward direction, bent down."""


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@dataclass(frozen=True)
class QuadrupedParams:
    body_length: float = param(0.8, 0.65, 0.95, "length of the ellipsoidal body along x")
    body_height: float = param(0.32, 0.26, 0.38, "height of the body")
    body_width: float = param(0.28, 0.22, 0.34, "width of the body along z")
    leg_length: float = param(0.38, 0.3, 0.46, "hip to foot centre")
    leg_radius: float = param(0.045, 0.038, 0.055, "radius of the legs")
    front_swing: float = param(0.0, -0.7, 0.7, "swing of the front leg on +z about its hip (radians, + forward)")
    neck_length: float = param(0.3, 0.22, 0.36, "shoulder joint to head joint")
    neck_radius: float = param(0.06, 0.05, 0.075, "radius of the neck")
    neck_pitch: float = param(0.9, 0.5, 1.3, "neck above the horizontal (radians)")
    head_length: float = param(0.3, 0.24, 0.34, "length of the head")
    head_turn: float = param(0.0, -0.9, 0.9, "turn of the head about the neck's axis (radians)")
    tail_length: float = param(0.35, 0.25, 0.45, "length of the tail along its curve")
    tail_radius: float = param(0.03, 0.025, 0.035, "radius of the tail")
    tail_raise: float = param(0.4, 0.2, 0.7, "tail's start above the horizontal, backwards (radians)")
    tail_curl: float = param(0.5, 0.0, 2.2, "upward bend along the tail, start to tip (radians)")
    palette: int = param(0, 0, 3, "colour scheme", integer=True, shape=False)


def _foot_radius(p: QuadrupedParams) -> float:
    return 1.15 * p.leg_radius


def _body_center(p: QuadrupedParams) -> np.ndarray:
    return _p(0.0, p.leg_length + _foot_radius(p) + 0.35 * 0.5 * p.body_height, 0.0)


def _hips(p: QuadrupedParams) -> list[np.ndarray]:
    """Hip joints, front (+x) on +z first: that leg swings; inside the body near its underside."""
    a, c = 0.5 * p.body_length, 0.5 * p.body_width
    y = p.leg_length + _foot_radius(p)
    return [_p(sx * 0.62 * a, y, sz * 0.55 * c) for sx, sz in ((1, 1), (1, -1), (-1, 1), (-1, -1))]


def _feet(p: QuadrupedParams) -> list[np.ndarray]:
    """Centres of the feet (spheres); the swinging leg's turned forward by ``front_swing``."""
    out = []
    for k, hip in enumerate(_hips(p)):
        s = p.front_swing if k == 0 else 0.0
        out.append(hip + p.leg_length * _p(np.sin(s), -np.cos(s), 0.0))
    return out


def _shoulder(p: QuadrupedParams) -> np.ndarray:
    return _body_center(p) + _p(0.75 * 0.5 * p.body_length, 0.25 * 0.5 * p.body_height, 0.0)


def _neck_axis(p: QuadrupedParams) -> np.ndarray:
    return _p(np.cos(p.neck_pitch), np.sin(p.neck_pitch), 0.0)


def _head_joint(p: QuadrupedParams) -> np.ndarray:
    return _shoulder(p) + p.neck_length * _neck_axis(p)


def _head_frame(p: QuadrupedParams) -> np.ndarray:
    """(3, 3) columns: the head's forward, up and side; fixed to the neck, then turned about its axis."""
    forward = _rot(Z, -HEAD_BEND) @ _neck_axis(p)
    up = np.cross(Z, forward)
    R = _rot(_neck_axis(p), p.head_turn)
    return R @ np.column_stack([forward, up, Z])


def _nose(p: QuadrupedParams) -> np.ndarray:
    """The front tip of the head."""
    f = _head_frame(p)[:, 0]
    return _head_joint(p) + (0.3 + 0.5) * p.head_length * f


def _tail_points(p: QuadrupedParams) -> np.ndarray:
    """(TAIL_SEGMENTS + 1, 3) the tail's curve from its root (inside the body) to the tip's centre."""
    root = _body_center(p) + _p(-0.85 * 0.5 * p.body_length, 0.3 * 0.5 * p.body_height, 0.0)
    ds = p.tail_length / TAIL_SEGMENTS
    pts = [root]
    for i in range(TAIL_SEGMENTS):
        angle = p.tail_raise + p.tail_curl * (i + 0.5) / TAIL_SEGMENTS  # turning upwards (clockwise seen from +z)
        pts.append(pts[-1] + ds * _p(-np.cos(angle), np.sin(angle), 0.0))
    return np.array(pts)


def _tail_tip(p: QuadrupedParams) -> np.ndarray:
    pts = _tail_points(p)
    d = pts[-1] - pts[-2]
    return pts[-1] + p.tail_radius * d / np.linalg.norm(d)


def quadruped_parts(p: QuadrupedParams) -> list[Part]:
    fur = FURS[p.palette]
    a, b, c = 0.5 * p.body_length, 0.5 * p.body_height, 0.5 * p.body_width
    parts = [Part("body", ellipsoid(_body_center(p), (a, b, c)), fur)]
    r_foot = _foot_radius(p)
    for k, (hip, foot) in enumerate(zip(_hips(p), _feet(p))):
        leg = union([bar(hip, foot, p.leg_radius), ellipsoid(foot, (r_foot,) * 3)])
        parts.append(Part("front_leg" if k == 0 else "leg", leg, _shade(fur, 0.8 if k == 0 else 0.85)))
    parts.append(Part("neck", bar(_shoulder(p), _head_joint(p), p.neck_radius), _shade(fur, 1.1)))
    F = _head_frame(p)
    hl = p.head_length
    N = _head_joint(p)
    parts.append(Part("head", ellipsoid(N + 0.3 * hl * F[:, 0], (0.5 * hl, 0.3 * hl, 0.32 * hl), F), _shade(fur, 1.15)))
    for side in (1, -1):
        ear_c = N + 0.12 * hl * F[:, 0] + 0.3 * hl * F[:, 1] + side * 0.16 * hl * F[:, 2]
        parts.append(Part("ear", ellipsoid(ear_c, (0.08 * hl, 0.16 * hl, 0.05 * hl), F), _shade(fur, 0.6)))
    pts = _tail_points(p)
    links = [bar(pts[i], pts[i + 1], p.tail_radius) for i in range(TAIL_SEGMENTS)]
    joints = [ellipsoid(x, (p.tail_radius,) * 3) for x in pts[1:]]
    parts.append(Part("tail", union(links + joints), _shade(fur, 0.7)))
    return parts


def _foot_bottom(p: QuadrupedParams, k: int) -> np.ndarray:
    return _feet(p)[k] - _p(0.0, _foot_radius(p), 0.0)


def _body_exit(p: QuadrupedParams, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Where the ray from ``origin`` (inside the body) along the unit ``direction`` leaves the body's surface."""
    radii = 0.5 * _p(p.body_length, p.body_height, p.body_width)
    o, d = (origin - _body_center(p)) / radii, direction / radii
    a, b, c = d @ d, 2.0 * o @ d, o @ o - 1.0
    return origin + (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a) * direction


def _leg_root(p: QuadrupedParams) -> np.ndarray:
    """Where the swinging leg's turn starts to fade: on its axis, one leg radius below the body's surface.

    The fade then ends where the leg meets the body, so the leg's root bends rather than the body
    (the hip itself is inside the body, far from the leg's surface).
    """
    s = p.front_swing
    d = _p(np.sin(s), -np.cos(s), 0.0)
    return _body_exit(p, _hips(p)[0], d) + p.leg_radius * d


def _neck_root(p: QuadrupedParams) -> np.ndarray:
    """Where the neck's turn starts to fade: on its axis, one neck radius out of the body."""
    u = _neck_axis(p)
    return _body_exit(p, _shoulder(p), u) + p.neck_radius * u


def _toe(p: QuadrupedParams) -> np.ndarray:
    """The swinging leg's end on its axis (its foot's bottom when it stands): turns with the leg."""
    s = p.front_swing
    return _hips(p)[0] + (p.leg_length + _foot_radius(p)) * _p(np.sin(s), -np.cos(s), 0.0)


def _standing_feet(p: QuadrupedParams) -> np.ndarray:
    """(3, 3) the bottoms of the three feet that stay on the floor (all but the swinging one)."""
    return np.array([_foot_bottom(p, k) for k in (1, 2, 3)])


def _all_feet(p: QuadrupedParams) -> np.ndarray:
    return np.array([_foot_bottom(p, k) for k in range(4)])


QUADRUPED = Family(
    name="quadruped",
    object_name="toy animal",
    params_type=QuadrupedParams,
    parts=quadruped_parts,
    edit_specs=(
        EditSpec("front_swing", "leg_forward", "leg_back", _toe, _standing_feet, ("front_leg",),
                 step=0.6, turn=Turn(axis=lambda p: Z, pivot=_leg_root, radius=lambda p: p.leg_radius)),
        EditSpec("neck_pitch", "neck_up", "neck_down", _nose, _all_feet, ("head", "ear"),
                 step=0.4, turn=Turn(axis=lambda p: Z, pivot=_neck_root, radius=lambda p: p.neck_radius)),
        EditSpec("head_turn", "head_left", "head_right", _nose, _all_feet, ("head",),
                 step=0.8, turn=Turn(axis=_neck_axis, pivot=_head_joint, radius=lambda p: 0.8 * p.neck_length)),
        EditSpec("tail_curl", "tail_up", "tail_down", _tail_tip, _all_feet, ("tail",),
                 step=0.5 * np.pi, turn=Turn(axis=lambda p: -Z, pivot=_tail_tip, radius=lambda p: p.tail_length)),
    ),
    n_vertices=5000,
    max_edge=lambda p: 2 * np.pi * min(p.tail_radius, p.leg_radius) / 9,
)
