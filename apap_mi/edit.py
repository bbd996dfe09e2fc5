"""Edit instructions: handles K_h with targets T_h, anchors K_a with targets T_a (paper Sec. 3.1).

Two file forms are read:
- the official APAP-Bench keypoint files, one ``index x y z`` per line
  (``user_single_keypoints.txt``: handle index and target; ``constraint_single_keypoints.txt``: anchor
  index and position), indices into the mesh file's vertex list;
- an edit JSON that names points by position, snapped to the nearest vertex so an edit survives
  remeshing::

      {"handles": [{"position": [x, y, z], "target": [x, y, z]}],
       "anchors": [{"position": [x, y, z]}],
       "region_radius": 0.01}

Positions and targets are in the mesh file's units; ``region_radius`` is in normalised units.

Keypoint files are never grown twice. The supplementary grows every handle and anchor into the vertices
within r = 0.01 ("region handles/anchors"), yet the released code grows nothing: it reads every listed
vertex of both files as a handle or an anchor (scripts/exp/deform_meshes.py and deform_meshes_arap.py,
"the same sets of handles and anchors" for the baselines), so where the paper's runs used regions they
are the files' lines. The rule (:func:`read_keypoints`): a file that lists two vertices within 2r of each
other (a region of radius r about a seed spans at most 2r) already lists regions, and its edit is used
as listed (its ``region_radius`` is 0); otherwise every listed vertex is a seed, grown as an edit JSON's
are. ``--region-radius R`` still applies R to any edit (0: never grow).

A handle may also turn the surface around it (supplementary, "Complex 3D Deformation Examples";
Yu et al. 2004): ``"rotation": [rx, ry, rz]`` (axis-angle, radians), ``"radius": r`` (geodesic, mesh
file units) and optionally ``"pivot": [x, y, z]`` (mesh file units; default: the handle's position)::

      {"handles": [{"position": [0, 1, 0], "target": [0.5, 1.2, 0], "rotation": [0, 0, -1.5708],
                    "pivot": [0, 0.6, 0], "radius": 0.4}],
       "anchors": [{"position": [0, 0, 0]}]}

The faces from the handle up to the pivot (in geodesic distance from the handle, to the surface
nearest the pivot) turn by the full rotation; beyond the pivot the rotation fades to none over
``radius`` (:mod:`apap_mi.transforms`). For an articulation put the pivot at the root of the part that
turns (on a leg's axis where it meets the body); for a bend leave it at the handle and give the
length that bends as ``radius``. A rotating handle may leave out ``target``: it is then where the
rotation about the pivot carries the handle. On a 2D mesh rotations turn about z only
(``[0, 0, rz]``). Rotations are used by ``DeformConfig(init='transforms')`` or
``'transforms_poisson'`` (``--init transforms``); the keypoint files cannot hold them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apap_mi.geometry.mesh import Mesh
from apap_mi.errors import UserError, readable_file

DEFAULT_REGION_RADIUS = 0.01
"""r of the supplementary: region handles/anchors gather the vertices within this radius (normalised units)."""

MAX_ROTATION = 2.0 * np.pi
"""Largest accepted rotation angle (radians): a bigger one is almost always degrees typed as radians."""

PIVOT_MARGIN = 0.1
"""A pivot may lie outside the mesh's bounding box by at most this fraction of the box's diagonal."""


class EditError(UserError, ValueError):
    """An edit instruction that cannot be applied; the message says why."""


@dataclass
class Edit:
    """Handles and anchors on a mesh, in the mesh's normalised units.

    Attributes:
        handle_ids: (H,) vertex indices of K_h.
        handle_targets: (H, 3) T_h.
        anchor_ids: (A,) vertex indices of K_a.
        anchor_targets: (A, 3) T_a (the anchors' source positions for a pure deformation).
        region_radius: r for :meth:`with_regions`.
        handle_rotations: (H, 3) axis-angle rotation of each handle (radians); None -> zeros (no rotation).
        handle_pivots: (H, 3) pivot of each handle's rotation; a NaN row (the default, None -> all NaN)
            means "at the handle vertex" (:meth:`pivot_points`).
        handle_radii: (H,) geodesic fade-out width of each handle's rotation beyond its pivot; 0 (the
            default, None -> zeros) for a handle that only translates.
    """

    handle_ids: np.ndarray
    handle_targets: np.ndarray
    anchor_ids: np.ndarray
    anchor_targets: np.ndarray
    region_radius: float = DEFAULT_REGION_RADIUS
    handle_rotations: np.ndarray | None = None
    handle_pivots: np.ndarray | None = None
    handle_radii: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.handle_ids = np.asarray(self.handle_ids, dtype=np.int64).reshape(-1)
        self.anchor_ids = np.asarray(self.anchor_ids, dtype=np.int64).reshape(-1)
        self.handle_targets = np.asarray(self.handle_targets, dtype=np.float64).reshape(-1, 3)
        self.anchor_targets = np.asarray(self.anchor_targets, dtype=np.float64).reshape(-1, 3)
        self.region_radius = float(self.region_radius)
        H = len(self.handle_ids)
        self.handle_rotations = (np.zeros((H, 3)) if self.handle_rotations is None
                                 else np.asarray(self.handle_rotations, dtype=np.float64).reshape(-1, 3))
        self.handle_pivots = (np.full((H, 3), np.nan) if self.handle_pivots is None
                              else np.asarray(self.handle_pivots, dtype=np.float64).reshape(-1, 3))
        self.handle_radii = (np.zeros(H) if self.handle_radii is None
                             else np.asarray(self.handle_radii, dtype=np.float64).reshape(-1))

    @property
    def has_rotations(self) -> bool:
        """True when some handle turns the surface around it (a non-zero rotation)."""
        return bool(np.any(self.handle_rotations != 0))

    @property
    def rotating(self) -> np.ndarray:
        """(H,) bool: the handles whose rotation acts (non-zero rotation and radius > 0)."""
        return np.any(self.handle_rotations != 0, axis=1) & (self.handle_radii > 0)

    def pivot_points(self, V: np.ndarray) -> np.ndarray:
        """(H, 3) pivots, the handle vertex of ``V`` (V, 3) where none was given."""
        default = np.isnan(self.handle_pivots).any(axis=1)
        return np.where(default[:, None], V[self.handle_ids], self.handle_pivots)

    def validate(self, n_vertices: int, V: np.ndarray | None = None) -> "Edit":
        """Raise :class:`EditError` unless the edit is usable on a mesh with ``n_vertices`` vertices.

        With the mesh's positions ``V`` (V, 3), pivots are also checked against its bounding box and
        rotations of a planar mesh against its plane.
        """
        if len(self.handle_ids) == 0:
            raise EditError("the edit has no handles: give at least one handle vertex with a target")
        if len(self.anchor_ids) == 0:
            raise EditError(
                "the edit has no anchors: give at least one anchor vertex (without anchors the deformation "
                "is defined only up to a translation; the paper uses the vertex nearest the centre of mass)"
            )
        if len(self.handle_targets) != len(self.handle_ids):
            raise EditError(f"{len(self.handle_ids)} handles but {len(self.handle_targets)} targets")
        if len(self.anchor_targets) != len(self.anchor_ids):
            raise EditError(f"{len(self.anchor_ids)} anchors but {len(self.anchor_targets)} positions")
        for name, ids in (("handle", self.handle_ids), ("anchor", self.anchor_ids)):
            bad = ids[(ids < 0) | (ids >= n_vertices)]
            if len(bad):
                raise EditError(f"{name} index {int(bad[0])} is out of range: the mesh has {n_vertices} vertices (0..{n_vertices - 1})")
        for name, X in (("handle target", self.handle_targets), ("anchor position", self.anchor_targets)):
            if not np.all(np.isfinite(X)):
                row = int(np.flatnonzero(~np.all(np.isfinite(X), axis=1))[0])
                raise EditError(f"{name} {row} is not finite: {X[row].tolist()}")
        both = np.intersect1d(self.handle_ids, self.anchor_ids)
        if len(both):
            raise EditError(f"vertex {int(both[0])} is both a handle and an anchor; a vertex can only be one of them")
        if len(np.unique(self.handle_ids)) != len(self.handle_ids):
            raise EditError("a handle vertex is listed twice")
        if not (self.region_radius >= 0 and np.isfinite(self.region_radius)):
            raise EditError(f"region_radius must be a finite number >= 0, got {self.region_radius}")
        self._validate_rotations(V)
        return self

    def _validate_rotations(self, V: np.ndarray | None) -> None:
        H = len(self.handle_ids)
        for name, X, shape in (("handle_rotations", self.handle_rotations, (H, 3)),
                               ("handle_pivots", self.handle_pivots, (H, 3)), ("handle_radii", self.handle_radii, (H,))):
            if X.shape != shape:
                raise EditError(f"{H} handles but {name} has shape {X.shape}; give one row per handle")
        for k in range(H):
            omega, pivot, radius = self.handle_rotations[k], self.handle_pivots[k], self.handle_radii[k]
            if not np.all(np.isfinite(omega)):
                raise EditError(f"handle {k}: rotation is not finite: {omega.tolist()}")
            angle = float(np.linalg.norm(omega))
            if angle > MAX_ROTATION:
                raise EditError(f"handle {k}: rotation angle {angle:.4g} exceeds 2π: a rotation is an axis-angle vector "
                                f"in radians (90° is 1.5708); degrees given as radians?")
            if not (np.isfinite(radius) and radius >= 0):
                raise EditError(f"handle {k}: radius must be a finite number > 0, got {radius}")
            if angle > 0 and radius == 0:
                raise EditError(f"handle {k}: a rotation needs a radius > 0 (the geodesic distance over which it fades "
                                "out beyond the pivot)")
            if angle == 0 and radius > 0:
                raise EditError(f"handle {k}: a radius without a rotation has no effect; give a rotation too")
            if np.isnan(pivot).any() and not np.isnan(pivot).all() or np.isinf(pivot).any():
                raise EditError(f"handle {k}: pivot is not finite: {pivot.tolist()}")
            if angle == 0 and not np.isnan(pivot).all():
                raise EditError(f"handle {k}: a pivot without a rotation has no effect; give a rotation too")
        if V is None:
            return
        if _is_planar(V) and np.any(self.handle_rotations[:, :2] != 0):
            k = int(np.flatnonzero(np.any(self.handle_rotations[:, :2] != 0, axis=1))[0])
            raise EditError(f"handle {k}: the mesh is 2D (z = 0), so a rotation turns about z only: give [0, 0, rz], "
                            f"got {self.handle_rotations[k].tolist()}")
        lo, hi = V.min(axis=0), V.max(axis=0)
        margin = PIVOT_MARGIN * float(np.linalg.norm(hi - lo))
        for k, pivot in enumerate(self.handle_pivots):
            if not np.isnan(pivot).any() and (np.any(pivot < lo - margin) or np.any(pivot > hi + margin)):
                raise EditError(f"handle {k}: pivot {pivot.tolist()} lies outside the mesh's bounding box "
                                f"{lo.tolist()}..{hi.tolist()} (normalised units, {PIVOT_MARGIN:g} of its diagonal "
                                "allowed beyond it); put the pivot where the part that turns meets the rest")

    def with_regions(self, V: np.ndarray, handles: bool, anchors: bool = True) -> "Edit":
        """Region handles/anchors (supplementary Sec. B): add every vertex within ``region_radius``.

        A region vertex takes its seed's displacement (handles) or keeps its own position offset by
        the seed's (anchors); around a rotating handle it takes the seed's rigid motion, T_h + R (V_j -
        V_h). Region handles carry no rotation of their own (the seed's reaches them through the
        geodesic weights). Vertices reached by both an anchor and a handle region stay anchors.
        """
        hid, ht = self.handle_ids, self.handle_targets
        aid, at = self.anchor_ids, self.anchor_targets
        if anchors:
            aid, at, _ = _grow(V, aid, at, self.region_radius, exclude=hid)
        seeds = np.arange(len(hid))
        if handles:
            hid, ht, seeds = _grow(V, hid, ht, self.region_radius, exclude=aid, rotations=self.handle_rotations)
        grown = np.arange(len(hid)) >= len(self.handle_ids)
        return dataclasses.replace(
            self, handle_ids=hid, handle_targets=ht, anchor_ids=aid, anchor_targets=at,
            handle_rotations=np.where(grown[:, None], 0.0, self.handle_rotations[seeds]),
            handle_pivots=np.where(grown[:, None], np.nan, self.handle_pivots[seeds]),
            handle_radii=np.where(grown, 0.0, self.handle_radii[seeds]))

    def handle_displacement(self, V0: np.ndarray) -> np.ndarray:
        """D_h = T_h - V_h: (H, 3)."""
        return self.handle_targets - V0[self.handle_ids]

    def to_json(self, mesh: Mesh) -> dict:
        """The JSON form, positions in the mesh file's units (a rotating handle's radius too)."""
        to_in = mesh.normalization.to_input
        handles = []
        for k, (i, t) in enumerate(zip(self.handle_ids, self.handle_targets)):
            entry = {"position": to_in(mesh.V[i]).tolist(), "target": to_in(t).tolist()}
            if np.any(self.handle_rotations[k] != 0):
                entry["rotation"] = self.handle_rotations[k].tolist()
                if not np.isnan(self.handle_pivots[k]).any():
                    entry["pivot"] = to_in(self.handle_pivots[k]).tolist()
                entry["radius"] = float(self.handle_radii[k] / mesh.normalization.scale)
            handles.append(entry)
        return {
            "handles": handles,
            "anchors": [{"position": to_in(t).tolist()} for t in self.anchor_targets],
            "region_radius": self.region_radius,
        }


def _is_planar(V: np.ndarray) -> bool:
    """The test of :attr:`Mesh.is_planar` on positions alone."""
    return bool(np.ptp(V[:, 2]) <= 1e-9 * max(1.0, np.ptp(V)) and abs(V[0, 2]) <= 1e-9)


def rotation_matrix(omega: np.ndarray) -> np.ndarray:
    """R = exp([ω]_x) of axis-angle vectors (Rodrigues): (..., 3) -> (..., 3, 3)."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = np.zeros(omega.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -omega[..., 2], omega[..., 1], -omega[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = theta < 1e-8  # sin θ / θ and (1 - cos θ) / θ² by their series: no 0 / 0
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def _grow(V, ids, targets, r, exclude, rotations=None):
    """``ids``, ``targets`` with every vertex within ``r`` of a seed added, and each entry's seed index."""
    seeds = np.arange(len(ids))
    if r <= 0 or len(ids) == 0:
        return ids, targets, seeds
    from scipy.spatial import cKDTree

    tree = cKDTree(V)
    new_ids, new_t, new_seeds = [ids], [targets], [seeds]
    seen = set(ids.tolist()) | set(np.asarray(exclude).tolist())
    for k, (i, t) in enumerate(zip(ids, targets)):
        offset = t - V[i]
        turn = rotations is not None and np.any(rotations[k] != 0)
        R = rotation_matrix(rotations[k]) if turn else None
        for j in tree.query_ball_point(V[i], r):
            if j not in seen:
                seen.add(j)
                new_ids.append(np.array([j]))
                new_t.append((t + R @ (V[j] - V[i]) if turn else V[j] + offset)[None])
                new_seeds.append(np.array([k]))
    return np.concatenate(new_ids), np.concatenate(new_t), np.concatenate(new_seeds)


# ----------------------------------------------------------------------------------------------
# Readers


def _read_keypoint_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    readable_file(path, "keypoint file")
    ids, xyz = [], []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 4:
            raise EditError(f"{path}:{n}: expected 'index x y z', got {line!r}")
        try:
            ids.append(int(parts[0]))
            xyz.append([float(p) for p in parts[1:]])
        except ValueError as exc:
            raise EditError(f"{path}:{n}: expected 'index x y z' with numbers, got {line!r}") from exc
    return np.asarray(ids, dtype=np.int64), np.asarray(xyz, dtype=np.float64).reshape(-1, 3)


def _map_file_indices(mesh: Mesh, ids: np.ndarray, path: Path) -> np.ndarray:
    src = mesh.source_index
    if src is None:
        return ids
    bad = ids[(ids < 0) | (ids >= len(src))]
    if len(bad):
        raise EditError(f"{path}: vertex index {int(bad[0])} is out of range: the mesh file has {len(src)} vertices")
    mapped = src[ids]
    if np.any(mapped < 0):
        raise EditError(f"{path}: vertex {int(ids[mapped < 0][0])} was removed while cleaning the mesh (unreferenced)")
    return mapped


def lists_region(V: np.ndarray, ids: np.ndarray, radius: float) -> bool:
    """True when two of the vertices ``ids`` of ``V`` (V, 3) lie within 2 ``radius`` of each other, i.e.
    the list already holds a region of radius ``radius`` (or several seeds closer than a region's size)."""
    from scipy.spatial import cKDTree

    ids = np.unique(ids)
    if radius <= 0 or len(ids) < 2:
        return False
    return bool(cKDTree(V[ids]).query_pairs(2.0 * radius))


def read_keypoints(handles_file: str | os.PathLike, anchors_file: str | os.PathLike, mesh: Mesh,
                   region_radius: float = DEFAULT_REGION_RADIUS) -> Edit:
    """An :class:`Edit` from the official APAP-Bench keypoint files (indices of the mesh file).

    Its ``region_radius`` is ``region_radius``, or 0 when either file already lists a region
    (:func:`lists_region`; the rule is in the module docstring), so it is never grown twice.
    """
    hp, ap = Path(handles_file), Path(anchors_file)
    hid, ht = _read_keypoint_file(hp)
    aid, at = _read_keypoint_file(ap)
    hid = _map_file_indices(mesh, hid, hp)
    aid = _map_file_indices(mesh, aid, ap)
    edit = Edit(hid, mesh.normalization.to_unit(ht), aid, mesh.normalization.to_unit(at), region_radius)
    edit.validate(len(mesh.V))  # indices in range before they are looked up
    if lists_region(mesh.V, hid, region_radius) or lists_region(mesh.V, aid, region_radius):
        edit = dataclasses.replace(edit, region_radius=0.0)
    return edit


def _xyz(entry: dict, key: str, where: str) -> np.ndarray:
    if not isinstance(entry, dict) or key not in entry:
        raise EditError(f"{where}: missing '{key}' (expected {{\"{key}\": [x, y, z]}})")
    raw = entry[key]
    try:
        value = np.asarray(raw, dtype=np.float64) if isinstance(raw, (list, tuple)) else None
    except (TypeError, ValueError):
        value = None
    if value is None or value.shape != (3,):
        form = " (axis-angle [rx, ry, rz] in radians, not a quaternion)" if key == "rotation" else ""
        raise EditError(f"{where}: '{key}' must be a list of three numbers{form}, got {raw!r}")
    if not np.all(np.isfinite(value)):
        raise EditError(f"{where}: '{key}' is not finite: {entry[key]!r}")
    return value


def edit_from_dict(data: dict, mesh: Mesh, where: str = "edit") -> Edit:
    """An :class:`Edit` from the JSON form, snapping positions to the nearest vertex of ``mesh``."""
    from scipy.spatial import cKDTree

    if not isinstance(data, dict):
        raise EditError(f"{where}: expected a JSON object with 'handles' and 'anchors'")
    tree = cKDTree(mesh.V)
    to_unit = mesh.normalization.to_unit
    h_ids, h_t, a_ids, a_t = [], [], [], []
    rotations, pivots, radii = [], [], []
    for k, h in enumerate(data.get("handles", [])):
        at = f"{where}: handles[{k}]"
        p = to_unit(_xyz(h, "position", at))
        i = int(tree.query(p)[1])
        omega, pivot, radius = _handle_rotation(h, mesh, at)
        if "target" in h or not np.any(omega):
            target = to_unit(_xyz(h, "target", at))
        else:  # where turning about the pivot carries the handle
            c = mesh.V[i] if np.isnan(pivot).any() else pivot
            target = c + rotation_matrix(omega) @ (mesh.V[i] - c)
        h_ids.append(i)
        h_t.append(target)
        rotations.append(omega)
        pivots.append(pivot)
        radii.append(radius)
    for k, a in enumerate(data.get("anchors", [])):
        p = to_unit(_xyz(a, "position", f"{where}: anchors[{k}]"))
        i = int(tree.query(p)[1])
        a_ids.append(i)
        a_t.append(mesh.V[i])
    radius = data.get("region_radius", DEFAULT_REGION_RADIUS)
    if not isinstance(radius, (int, float)):
        raise EditError(f"{where}: region_radius must be a number, got {radius!r}")
    edit = Edit(np.array(h_ids), np.array(h_t).reshape(-1, 3), np.array(a_ids), np.array(a_t).reshape(-1, 3), float(radius),
                handle_rotations=np.array(rotations).reshape(-1, 3), handle_pivots=np.array(pivots).reshape(-1, 3),
                handle_radii=np.array(radii))
    return edit.validate(len(mesh.V), mesh.V)


def _handle_rotation(h: dict, mesh: Mesh, where: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(rotation (3,), pivot (3,) normalised or NaN, radius normalised) of a handle's JSON entry."""
    if "rotation" not in h:
        for key in ("pivot", "radius"):
            if key in h:
                raise EditError(f"{where}: '{key}' without 'rotation' has no effect; give \"rotation\": [rx, ry, rz] "
                                "(axis-angle, radians) too")
        return np.zeros(3), np.full(3, np.nan), 0.0
    omega = _xyz(h, "rotation", where)
    if np.linalg.norm(omega) > MAX_ROTATION:
        raise EditError(f"{where}: 'rotation' {h['rotation']!r} turns by more than 2π: it is an axis-angle vector in "
                        "radians (90° is 1.5708); degrees given as radians?")
    if mesh.is_planar and np.any(omega[:2] != 0):
        raise EditError(f"{where}: the mesh is 2D (z = 0), so a rotation turns about z only: give [0, 0, rz], "
                        f"got {h['rotation']!r}")
    if "radius" not in h:
        raise EditError(f"{where}: a 'rotation' needs a 'radius' (geodesic distance, mesh file units, over which it "
                        "fades out beyond the pivot)")
    r = h["radius"]
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not (np.isfinite(r) and r > 0):
        raise EditError(f"{where}: 'radius' must be a number > 0 (mesh file units), got {r!r}")
    pivot = np.full(3, np.nan)
    if "pivot" in h:
        p_in = _xyz(h, "pivot", where)
        V_in = mesh.normalization.to_input(mesh.V)
        lo, hi = V_in.min(axis=0), V_in.max(axis=0)
        margin = PIVOT_MARGIN * float(np.linalg.norm(hi - lo))
        if np.any(p_in < lo - margin) or np.any(p_in > hi + margin):
            raise EditError(f"{where}: 'pivot' {p_in.tolist()} lies outside the mesh's bounding box "
                            f"{np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} (mesh file units); put it where "
                            "the part that turns meets the rest")
        pivot = mesh.normalization.to_unit(p_in)
    return omega, pivot, float(r) * mesh.normalization.scale


def read_edit_json(path: str | os.PathLike, mesh: Mesh) -> Edit:
    """Read an edit JSON file (see the module docstring)."""
    path = Path(path)
    readable_file(path, "edit file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise EditError(f"{path}: not valid JSON ({exc})") from exc
    return edit_from_dict(data, mesh, where=str(path))


def write_edit_json(edit: Edit, mesh: Mesh, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(edit.to_json(mesh), indent=2) + "\n")
    return path


def write_keypoints(edit: Edit, mesh: Mesh, directory: str | os.PathLike) -> None:
    """Write the official keypoint files (indices of the mesh as written by save_obj, file units)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    to_in = mesh.normalization.to_input
    (d / "user_single_keypoints.txt").write_text(
        "".join(f"{i} {' '.join(f'{c:.9g}' for c in to_in(t))}\n" for i, t in zip(edit.handle_ids, edit.handle_targets))
    )
    (d / "constraint_single_keypoints.txt").write_text(
        "".join(f"{i} {' '.join(f'{c:.9g}' for c in to_in(t))}\n" for i, t in zip(edit.anchor_ids, edit.anchor_targets))
    )
