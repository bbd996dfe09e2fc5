"""Camera rigs of the paper's experiments and the pinhole projection used to place markers.

All cameras are perspective pinholes that look at the origin with +y up, with a horizontal field of
view of ``FOV_X_DEG``. At that angle a camera at distance 1 sees exactly the square [-0.5, 0.5]^2 of
the plane z = 0, which is where a normalised 2D mesh lies.

Image coordinates are pixels with x to the right and y down, (0, 0) the top-left corner of the
top-left pixel (so the centre of pixel (i, j) is (j + 0.5, i + 0.5)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

FOV_X_DEG = 53.14
"""Horizontal field of view (degrees) of every rig camera, as in the official APAP code."""

UP = (0.0, 1.0, 0.0)

RIGS: dict[str, tuple[tuple[float, float, float], ...]] = {
    # one camera in front of the plane z = 0
    "2d": ((0.0, 0.0, 1.0),),
    # the same camera at 1.5: a normalised 2D mesh fills the middle two thirds, so an edit that makes it
    # wider or taller than the unit square stays in view (at distance 1 it touches the frame on two sides)
    "2d_far": ((0.0, 0.0, 1.5),),
    # front, right, left, back at radius 1.5 (the order of the official code's camera list)
    "3d": ((0.0, 0.0, 1.5), (1.5, 0.0, 0.0), (-1.5, 0.0, 0.0), (0.0, 0.0, -1.5)),
}

Views = Sequence[Sequence[float]] | str


def rig_views(views: Views) -> list[tuple[float, float, float]]:
    """Camera positions (N, 3) of a rig name ('2d', '3d') or of an explicit list of positions.

    Every position is checked: finite, away from the origin and not on the y axis (where "+y up"
    leaves the camera's roll undefined).
    """
    if isinstance(views, str):
        if views not in RIGS:
            raise ValueError(f"unknown camera rig '{views}'; use one of {sorted(RIGS)} or a list of positions")
        positions = RIGS[views]
    else:
        positions = views
    out = []
    for i, p in enumerate(positions):
        p = tuple(float(x) for x in p)
        if len(p) != 3 or not all(math.isfinite(x) for x in p):
            raise ValueError(f"view {i}: a camera position needs 3 finite coordinates, got {p}")
        camera_frame(p)  # raises for a degenerate position
        out.append(p)
    if not out:
        raise ValueError("no camera positions given")
    return out


def turntable_views(n: int, start: Sequence[float] = (0.0, 0.0, 1.5)) -> list[tuple[float, float, float]]:
    """``n`` positions obtained by rotating ``start`` about the y axis by k * 360/n degrees.

    From the default start this is front, right, back, left for n = 4 (azimuth measured from +z
    towards +x), the order of the official code's 360-degree pictures.
    """
    if n < 1:
        raise ValueError(f"a turntable needs at least one view, got {n}")
    x, y, z = (float(c) for c in start)
    out = []
    for k in range(n):
        a = 2.0 * math.pi * k / n
        c, s = math.cos(a), math.sin(a)
        out.append((c * x + s * z, y, -s * x + c * z))
    return out


def camera_frame(origin: Sequence[float], target: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(3, 3) rows right, up, forward of a camera at ``origin`` looking at ``target`` with +y up."""
    o = np.asarray(origin, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - o
    dist = np.linalg.norm(forward)
    if dist < 1e-9:
        raise ValueError(f"camera at {tuple(o)} coincides with its target")
    forward /= dist
    right = np.cross(forward, UP)
    norm = np.linalg.norm(right)
    if norm < 1e-6:
        raise ValueError(f"camera at {tuple(o)} looks along the y axis, so '+y up' does not fix its roll")
    right /= norm
    up = np.cross(right, forward)
    return np.stack([right, up, forward])


def project(points: np.ndarray, origin: Sequence[float], width: int, height: int,
            fov_x_deg: float = FOV_X_DEG) -> np.ndarray:
    """Pixel coordinates (N, 2), x right and y down, of world points (N, 3) seen from ``origin``.

    Points behind the camera get NaN.
    """
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    R = camera_frame(origin)
    q = (P - np.asarray(origin, dtype=np.float64)) @ R.T  # camera coordinates (right, up, forward)
    tan_half = math.tan(math.radians(fov_x_deg) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = q[:, 0] / (q[:, 2] * tan_half)  # in [-1, 1] across the width
        y = q[:, 1] / (q[:, 2] * tan_half) * (width / height)
    px = np.stack([(x + 1.0) * 0.5 * width, (1.0 - y) * 0.5 * height], axis=1)
    px[q[:, 2] <= 0] = np.nan
    return px
