"""Validation meshes and edits OUTSIDE the APAP-Synth families: animals, figures, tools, scans, images.

The embedded prior was trained on nine procedural furniture and container families; users bring other
things. These cases are what such users bring, built in code so they are reproducible:

    3D   parts (spheres, ellipsoids, tapered capsules, boxes) unioned with manifold3d and remeshed
         isotropically (:func:`apap_mi.synth.primitives.assemble`), part colours on the vertices; and a
         "scanned" blob, marching cubes of a sum of Gaussians with scanner-like bumps, irregular
         triangles and no colours
    2D   a silhouette picture (scikit-image's horse, or shapes drawn with shapely and PIL) written as PNG
         and meshed by ``apap-mi mesh2d``, the command a user runs on a picture

Each edit moves one or two handles at an extremity (an ear tip, a hoof, a hand, a jaw, a lobe) by a
small displacement |D_h|, 5-12 % of the bounding-box diagonal, mostly as a rotation about the joint the
part hangs from (so the move is one a body could make), with a few anchors on the feet, base or body.
Meshes are in normalised units (unit cube, identity ``normalization``), like the synthesiser's files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apap_mi.edit import DEFAULT_REGION_RADIUS, Edit, write_edit_json
from apap_mi.geometry.mesh import Mesh, MeshError, clean, face_components, load_mesh, save_obj, unit_box

KINDS = ("animal", "figure", "tool", "plant", "scan", "image")
"""What a case shows: an animal, a human figure, a tool, a branching plant, a scanned-looking shape, a 2D
mesh from a picture."""

DISPLACEMENT_RANGE = (0.05, 0.12)
"""Allowed |D_h| of every handle, as a fraction of the mesh's bounding-box diagonal."""

N_VERTICES_3D = 3000
"""Aimed-at vertex count of the 3D part unions (they run through a full optimisation on a CPU)."""

N_VERTICES_2D = 1500
"""``apap-mi mesh2d --vertices`` for the pictures."""

SEGMENTS = 32
"""Segments of the round primitives before remeshing (the remesher resamples them)."""


@dataclass
class OutsideCase:
    """One validation mesh with one edit, in the mesh's (normalised) units.

    Attributes:
        name: says what it is and what the edit does (``quadruped_ear_up``).
        kind: one of :data:`KINDS`.
        mesh: the source mesh; 2D cases are planar (z = 0) and textured by their picture.
        edit: handles at an extremity with small targets, anchors on the feet, base or body.
        description: the edit in words.
        image: (H, W, 3) uint8 picture the 2D mesh was made from (None in 3D).
    """

    name: str
    kind: str
    mesh: Mesh
    edit: Edit
    description: str
    image: np.ndarray | None = None

    @property
    def dim(self) -> str:
        return "2d" if self.mesh.is_planar else "3d"

    def displacement_fractions(self) -> np.ndarray:
        """(H,) |D_h| of each handle over the bounding-box diagonal of the mesh."""
        return np.linalg.norm(self.edit.handle_displacement(self.mesh.V), axis=1) / _diagonal(self.mesh.V)


def _diagonal(V: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(V, axis=0)))


def _case(name: str, kind: str, mesh: Mesh, handle_ids, handle_targets, anchor_ids, description: str,
          image: np.ndarray | None = None) -> OutsideCase:
    """Check the edit once (indices, disjointness, |D_h| in :data:`DISPLACEMENT_RANGE`) and wrap it."""
    if kind not in KINDS:
        raise ValueError(f"{name}: kind must be one of {KINDS}, got {kind!r}")
    anchor_ids = np.unique(np.asarray(anchor_ids, dtype=np.int64))
    edit = Edit(handle_ids, handle_targets, anchor_ids, mesh.V[anchor_ids], DEFAULT_REGION_RADIUS).validate(len(mesh.V))
    case = OutsideCase(name, kind, dataclasses.replace(mesh, name=name), edit, description, image)
    frac = case.displacement_fractions()
    lo, hi = DISPLACEMENT_RANGE
    if not np.all((frac >= lo) & (frac <= hi)):
        raise ValueError(f"{name}: handle displacements {np.round(frac, 3).tolist()} of the diagonal leave [{lo}, {hi}]")
    return case


# ----------------------------------------------------------------------------------------------
# Moves


def _rotation(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit vector ``axis`` (right hand)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K


def swing(X: np.ndarray, pivot, axis, chord: float) -> np.ndarray:
    """Rotate the points X (N, 3) rigidly about the line through ``pivot`` along ``axis`` so that X[0]
    moves by ``chord`` (the sign of ``axis`` picks the direction, right-hand rule).

    A handle at distance r from the axis moves by 2 r sin(θ / 2), so θ = 2 asin(chord / 2r).
    """
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(pivot, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    d = X[0] - p
    r = float(np.linalg.norm(d - np.dot(d, a) * a))
    if not chord < 2 * r:
        raise ValueError(f"a handle {r:.3g} from the axis cannot move by {chord:.3g} in a rotation")
    R = _rotation(a, 2.0 * np.arcsin(chord / (2.0 * r)))
    return (X - p) @ R.T + p


def _nearest(V: np.ndarray, points, k: int = 1) -> np.ndarray:
    """(P * k,) indices of the k vertices of V nearest each point (P, 3), in order."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(V).query(np.asarray(points, dtype=np.float64).reshape(-1, 3), k=k)
    return np.asarray(idx, dtype=np.int64).reshape(-1)


# ----------------------------------------------------------------------------------------------
# 3D parts (metres, +y up, animals facing +x, figures facing +z)


def _sphere(c, r: float):
    import manifold3d as m3

    return m3.Manifold.sphere(float(r), SEGMENTS).translate([float(v) for v in c])


def _ellipsoid(c, radii, rotate=(0.0, 0.0, 0.0)):
    """Ellipsoid with semi-axes ``radii`` (3,), turned by ``rotate`` (degrees about x, y, z), centred at c."""
    import manifold3d as m3

    e = m3.Manifold.sphere(1.0, SEGMENTS).scale([float(v) for v in radii]).rotate([float(v) for v in rotate])
    return e.translate([float(v) for v in c])


def _capsule(p0, p1, r0: float, r1: float | None = None):
    """Tapered capsule: the convex hull of a sphere of radius r0 at p0 and one of radius r1 at p1."""
    import manifold3d as m3

    return m3.Manifold.batch_hull([_sphere(p0, r0), _sphere(p1, r0 if r1 is None else r1)])


def _tip(p0, p1, r1: float) -> np.ndarray:
    """The far end of the capsule p0 -> p1: the point of its end cap on the axis."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    return p1 + r1 * d / np.linalg.norm(d)


def _assembled(name: str, object_name: str, parts, colored: bool = True, max_edge: float = np.inf):
    """(mesh, frame): the remeshed union in the unit cube (part colours or none) and metres -> unit map."""
    from apap_mi.synth.primitives import assemble

    V, F, labels = assemble(parts, n_vertices=N_VERTICES_3D, max_edge=max_edge)
    frame = unit_box(V, what=f"the {name}")
    colors = np.asarray([parts[i].color for i in labels], dtype=np.float32) if colored else None
    mesh = Mesh(V=frame.to_unit(V), F=F, colors=colors, name=name, object_name=object_name)
    return mesh, frame


FUR = (0.55, 0.36, 0.2)
DARK = (0.25, 0.17, 0.1)


def quadruped_cases() -> list[OutsideCase]:
    """A dog-like quadruped (body, neck, head with snout, four legs, two ears, tail): ear up, leg forward."""
    from apap_mi.synth.primitives import Part

    legs = {"front_left": (0.28, 0.09), "front_right": (0.28, -0.09), "hind_left": (-0.3, 0.09), "hind_right": (-0.3, -0.09)}
    ear_base = {z: np.array([0.5, 0.97, z]) for z in (0.05, -0.05)}
    ear_end = {z: np.array([0.57, 1.08, 1.4 * z]) for z in (0.05, -0.05)}
    parts = [
        Part("body", _capsule((-0.35, 0.56, 0.0), (0.3, 0.6, 0.0), 0.16, 0.17), FUR),
        Part("neck", _capsule((0.3, 0.62, 0.0), (0.46, 0.86, 0.0), 0.09, 0.075), FUR),
        Part("head", _ellipsoid((0.52, 0.92, 0.0), (0.13, 0.1, 0.095)), FUR),
        Part("snout", _capsule((0.55, 0.88, 0.0), (0.7, 0.85, 0.0), 0.055, 0.04), FUR),
        Part("tail", _capsule((-0.45, 0.62, 0.0), (-0.64, 0.8, 0.0), 0.035, 0.02), DARK),
    ]
    for leg, (x, z) in legs.items():
        parts.append(Part(leg, _capsule((x, 0.52, z), (x + 0.01, 0.045, z), 0.065, 0.045), FUR))
    for z in ear_base:
        parts.append(Part("ear", _capsule(ear_base[z], ear_end[z], 0.035, 0.015), DARK))
    mesh, frame = _assembled("quadruped", "dog", parts, max_edge=0.03)
    V = mesh.V
    diag = _diagonal(V)
    feet = {leg: frame.to_unit(np.array([x + 0.01, 0.0, z])) for leg, (x, z) in legs.items()}

    z = 0.05  # the left ear
    tip = _nearest(V, frame.to_unit(_tip(ear_base[z], ear_end[z], 0.015)))
    ear_up = swing(V[tip], frame.to_unit(ear_base[z]), (0.0, 0.0, 1.0), 0.07 * diag)
    all_feet = _nearest(V, np.stack(list(feet.values())), k=2)
    cases = [_case("quadruped_ear_up", "animal", mesh, tip, ear_up, all_feet,
                   "the left ear, leaning forward, turned about its base to stand more upright")]

    paw = _nearest(V, feet["front_left"])
    hip = frame.to_unit(np.array([0.28, 0.52, 0.09]))
    paw_forward = swing(V[paw], hip, (0.0, 0.0, 1.0), 0.07 * diag)
    others = _nearest(V, np.stack([feet[k] for k in ("front_right", "hind_left", "hind_right")]), k=2)
    cases.append(_case("quadruped_leg_forward", "animal", mesh, paw, paw_forward, others,
                       "the front left leg swung forward about the shoulder (a step)"))
    return cases


def rabbit_cases() -> list[OutsideCase]:
    """A sitting rabbit (round body, haunches, small front legs, head, two long ears, tail): ears up."""
    from apap_mi.synth.primitives import Part

    grey, pink, white = (0.62, 0.58, 0.55), (0.85, 0.6, 0.6), (0.92, 0.9, 0.88)
    ear_base = {z: np.array([0.16, 0.68, z]) for z in (0.05, -0.05)}
    ear_end = {z: np.array([0.03, 0.98, 1.8 * z]) for z in (0.05, -0.05)}
    parts = [
        Part("body", _ellipsoid((0.0, 0.3, 0.0), (0.27, 0.26, 0.2), (0.0, 0.0, -20.0)), grey),
        Part("head", _ellipsoid((0.2, 0.58, 0.0), (0.14, 0.12, 0.11), (0.0, 0.0, -15.0)), grey),
        Part("tail", _sphere((-0.27, 0.2, 0.0), 0.07), white),
    ]
    for z in (0.12, -0.12):
        parts += [
            Part("haunch", _ellipsoid((-0.07, 0.17, z), (0.17, 0.14, 0.08)), grey),
            Part("hind_foot", _ellipsoid((0.04, 0.035, z), (0.15, 0.035, 0.05)), grey),
            Part("front_leg", _capsule((0.14, 0.26, z * 0.55), (0.2, 0.035, z * 0.55), 0.045, 0.035), grey),
        ]
    for z in ear_base:
        parts.append(Part("ear", _capsule(ear_base[z], ear_end[z], 0.04, 0.028), pink))
    mesh, frame = _assembled("rabbit", "rabbit", parts, max_edge=0.035)
    V = mesh.V
    diag = _diagonal(V)
    tips = np.array([int(_nearest(V, frame.to_unit(_tip(ear_base[z], ear_end[z], 0.028)))[0]) for z in ear_base])
    up = np.array([0.3, 1.0, 0.0]) / np.linalg.norm([0.3, 1.0, 0.0])  # mostly up, a little forward: upright
    targets = V[tips] + 0.08 * diag * up
    feet = _nearest(V, frame.to_unit(np.array([[0.1, 0.0, 0.12], [0.1, 0.0, -0.12], [-0.02, 0.0, 0.12], [-0.02, 0.0, -0.12]])))
    return [_case("rabbit_ears_up", "animal", mesh, tips, targets, feet,
                  "both ear tips pulled up (and a little forward), the ears standing taller and more upright")]


def figure_cases() -> list[OutsideCase]:
    """A standing human figure, a plain mannequin without colours: the right hand raised sideways."""
    import manifold3d as m3

    from apap_mi.synth.primitives import Part

    c = (0.7, 0.7, 0.7)
    torso = m3.Manifold.batch_hull([_ellipsoid((0.0, 1.3, 0.0), (0.18, 0.12, 0.1)),
                                    _ellipsoid((0.0, 0.97, 0.0), (0.15, 0.1, 0.09))])
    parts = [
        Part("torso", torso, c),
        Part("neck", _capsule((0.0, 1.38, 0.0), (0.0, 1.55, 0.0), 0.05, 0.045), c),
        Part("head", _ellipsoid((0.0, 1.64, 0.01), (0.085, 0.11, 0.095)), c),
    ]
    for s in (1.0, -1.0):
        parts += [
            Part("upper_arm", _capsule((s * 0.19, 1.36, 0.0), (s * 0.25, 1.08, 0.0), 0.052, 0.042), c),
            Part("forearm", _capsule((s * 0.25, 1.08, 0.0), (s * 0.29, 0.83, 0.02), 0.042, 0.032), c),
            Part("hand", _ellipsoid((s * 0.3, 0.75, 0.02), (0.028, 0.07, 0.042)), c),
            Part("thigh", _capsule((s * 0.09, 0.93, 0.0), (s * 0.1, 0.5, 0.0), 0.078, 0.056), c),
            Part("shin", _capsule((s * 0.1, 0.5, 0.0), (s * 0.1, 0.09, 0.0), 0.056, 0.04), c),
            Part("foot", _ellipsoid((s * 0.1, 0.04, 0.05), (0.05, 0.04, 0.11)), c),
        ]
    mesh, frame = _assembled("figure", "person", parts, colored=False, max_edge=0.03)
    V = mesh.V
    diag = _diagonal(V)
    hand = _nearest(V, frame.to_unit(np.array([0.3, 0.68, 0.02])))
    shoulder = frame.to_unit(np.array([0.19, 1.36, 0.0]))
    raised = swing(V[hand], shoulder, (0.0, 0.0, 1.0), 0.08 * diag)  # +z axis: the arm turns outward and up
    feet = _nearest(V, frame.to_unit(np.array([[0.1, 0.0, 0.14], [0.1, 0.0, -0.05], [-0.1, 0.0, 0.14], [-0.1, 0.0, -0.05]])))
    return [_case("figure_hand_raise", "figure", mesh, hand, raised, feet,
                  "the right arm lifted sideways about the shoulder, the hand moving out and up")]


def hammer_cases() -> list[OutsideCase]:
    """A claw hammer (wooden handle, steel head with a round face and a curved claw): a longer handle."""
    import manifold3d as m3

    from apap_mi.synth.primitives import Part, box, cylinder

    wood, steel = (0.6, 0.4, 0.2), (0.55, 0.57, 0.6)
    face_end = np.array([0.085, 0.31, 0.0])
    claw_end = np.array([-0.105, 0.285, 0.0])
    face = m3.Manifold.cylinder(0.04, 0.018, 0.018, SEGMENTS).rotate([0.0, 90.0, 0.0]).translate([0.045, 0.31, 0.0])
    parts = [
        Part("handle", _capsule((0.0, 0.015, 0.0), (0.0, 0.3, 0.0), 0.016, 0.013), wood),
        Part("head", box((-0.04, 0.292, -0.014), (0.05, 0.328, 0.014)), steel),
        Part("face", face, steel),
        Part("claw", _capsule((-0.03, 0.315, 0.0), claw_end, 0.012, 0.004), steel),
        Part("grip_end", cylinder(0.0, 0.0, 0.0, 0.03, 0.019), wood),
    ]
    mesh, frame = _assembled("hammer", "hammer", parts, max_edge=0.008)
    V = mesh.V
    diag = _diagonal(V)
    head = _nearest(V, frame.to_unit(np.stack([face_end, claw_end])))
    longer = V[head] + np.array([0.0, 0.07 * diag, 0.0])  # the head pulled along the handle
    grip = _nearest(V, frame.to_unit(np.array([0.0, 0.0, 0.0])), k=4)
    return [_case("hammer_handle_longer", "tool", mesh, head, longer, grip,
                  "the head (face and claw) pulled up along the handle, a longer handle")]


def cactus_cases() -> list[OutsideCase]:
    """A saguaro cactus (trunk and two elbowed arms, branching) in a pot: one arm tipped outward."""
    from apap_mi.synth.primitives import Part, cylinder

    green, clay = (0.3, 0.55, 0.25), (0.7, 0.38, 0.25)
    elbow, arm_end = np.array([0.26, 0.5, 0.0]), np.array([0.26, 0.8, 0.0])
    parts = [
        Part("pot", cylinder(0.0, 0.0, 0.0, 0.16, 0.15, 0.19), clay),
        Part("trunk", _capsule((0.0, 0.12, 0.0), (0.0, 1.05, 0.0), 0.11, 0.09), green),
        Part("arm", _capsule((0.0, 0.5, 0.0), elbow, 0.07), green),
        Part("arm", _capsule(elbow, arm_end, 0.07, 0.06), green),
        Part("arm", _capsule((0.0, 0.65, 0.0), (-0.22, 0.62, 0.0), 0.065), green),
        Part("arm", _capsule((-0.22, 0.62, 0.0), (-0.22, 0.88, 0.0), 0.065, 0.055), green),
    ]
    mesh, frame = _assembled("cactus", "cactus", parts)
    V = mesh.V
    diag = _diagonal(V)
    tip = _nearest(V, frame.to_unit(_tip(elbow, arm_end, 0.06)))
    tipped = swing(V[tip], frame.to_unit(elbow), (0.0, 0.0, -1.0), 0.07 * diag)
    base = _nearest(V, frame.to_unit(np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.0, 0.1], [0.0, 0.0, -0.1]])))
    return [_case("cactus_arm_out", "plant", mesh, tip, tipped, base, "the right arm turned outward about its elbow")]


def scan_cases(seed: int = 7) -> list[OutsideCase]:
    """A "scanned" organic blob: marching cubes of a sum of Gaussians (a body, four lobes, small bumps).

    Like a raw scan it has no colours, irregular triangles (marching cubes' slivers included) and a
    surface roughened by bumps far smaller than the parts. Degenerate triangles are dropped and the largest
    component is kept, as the loader would.
    """
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    lobes = np.array([[0.55, 0.35, 0.1], [-0.5, 0.3, 0.25], [0.1, 0.3, -0.55], [0.05, 0.75, 0.05]])
    centers = np.concatenate([[[0.0, 0.0, 0.0], [0.0, -0.25, 0.0]], lobes, rng.uniform(-0.7, 0.7, (40, 3))])
    sigma = np.concatenate([[0.38, 0.36], [0.17, 0.17, 0.16, 0.15], np.full(40, 0.06)])
    weight = np.concatenate([[1.0, 0.8], [0.75, 0.75, 0.75, 0.75], rng.uniform(-0.12, 0.12, 40)])
    n = 44
    g = np.linspace(-1.1, 1.1, n)
    X = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1)
    field = sum(w * np.exp(-np.sum((X - c) ** 2, axis=-1) / (2.0 * s * s)) for c, s, w in zip(centers, sigma, weight))
    verts, faces, _, _ = marching_cubes(field, level=0.5, spacing=(g[1] - g[0],) * 3, allow_degenerate=False)
    # marching_cubes orients its triangles toward the larger values, here the inside: turn them outward
    V, F = verts + g[0], np.ascontiguousarray(faces[:, ::-1], dtype=np.int64)
    labels = face_components(F, len(V))
    keep = labels == np.argmax(np.bincount(labels))
    remap = np.cumsum(keep) - 1
    F = remap[F[keep[F[:, 0]]]]
    mesh = clean(Mesh(V=V[keep], F=F, name="scan", object_name="clay sculpture"))
    frame = unit_box(mesh.V, what="the scan")
    mesh = dataclasses.replace(mesh, V=frame.to_unit(mesh.V), source_index=None, log=[])
    V = mesh.V
    diag = _diagonal(V)
    lobe = frame.to_unit(lobes[0])
    d = (lobe - frame.to_unit(np.zeros(3))) / np.linalg.norm(lobe - frame.to_unit(np.zeros(3)))
    tip = np.array([int(np.argmax((V - lobe) @ d - 3.0 * np.linalg.norm(np.cross(V - lobe, d), axis=1)))])
    up = np.array([0.0, 1.0, 0.0])
    raised = V[tip] + 0.07 * diag * (d + up) / np.linalg.norm(d + up)
    bottom = np.argsort(V[:, 1])[:1]
    base = np.unique(np.concatenate([bottom, _nearest(V, V[bottom[0]] + np.array([[0.12, 0.0, 0.0], [-0.12, 0.0, 0.0], [0.0, 0.0, 0.12]]))]))
    return [_case("scan_blob_lobe_up", "scan", mesh, tip, raised, base,
                  "the tip of the side lobe pulled outward and up, the bottom held")]


# ----------------------------------------------------------------------------------------------
# 2D: pictures meshed by `apap-mi mesh2d`


def mesh_picture(image: np.ndarray, object_name: str, n_vertices: int = N_VERTICES_2D) -> tuple[Mesh, np.ndarray]:
    """Write ``image`` (H, W, 3) uint8 as PNG and run ``apap-mi mesh2d IMAGE --out DIR --vertices N --object
    NAME`` on it (the command line's own entry point, in this process); returns the mesh it wrote, loaded as
    ``apap-mi deform`` loads it but without renormalising, and the cleaned mask (H, W) bool it wrote."""
    from PIL import Image

    from apap_mi.cli import main

    with tempfile.TemporaryDirectory(prefix="apap_mi_outside_") as tmp:
        png, out = Path(tmp) / "picture.png", Path(tmp) / "mesh2d"
        Image.fromarray(image).save(png)
        argv = ["mesh2d", str(png), "--out", str(out), "--vertices", str(n_vertices), "--object", object_name]
        said = io.StringIO()
        with contextlib.redirect_stdout(said):
            code = main(argv)
        if code != 0:
            raise MeshError(f"`apap-mi {' '.join(argv)}` exited with {code}: {said.getvalue().strip()}")
        mesh = load_mesh(out / "mesh.obj", normalise=False)
        with Image.open(out / "mask.png") as im:
            mask = np.asarray(im.convert("L")) > 127
    return dataclasses.replace(mesh, source_index=None), mask


def pixel_frame(mask: np.ndarray, mesh: Mesh):
    """Map (N, 2) image points (column, row; PIL's continuous frame) to the mesh's (N, 3) units.

    ``mesh2d`` puts pixel centres at x = column + 0.5, y = H - row - 0.5 and normalises the outline's
    bounding box, which the mask's bounding box matches to a pixel; that is all an edit needs (handles
    and anchors snap to the nearest vertex).
    """
    H = mask.shape[0]
    rows, cols = np.nonzero(mask)
    lo = np.array([cols.min(), H - rows.max() - 1], dtype=np.float64)
    hi = np.array([cols.max() + 1, H - rows.min()], dtype=np.float64)
    scale = float(np.max(np.ptp(mesh.V[:, :2], axis=0))) / float(np.max(hi - lo))
    center = 0.5 * (mesh.V[:, :2].min(axis=0) + mesh.V[:, :2].max(axis=0))

    def to_mesh(P) -> np.ndarray:
        P = np.asarray(P, dtype=np.float64).reshape(-1, 2)
        up = np.column_stack([P[:, 0], H - P[:, 1]])
        return np.column_stack([(up - 0.5 * (lo + hi)) * scale + center, np.zeros(len(P))])

    return to_mesh


def _draw(size: tuple[int, int], layers) -> np.ndarray:
    """(H, W, 3) uint8 white picture with each (shapely geometry, RGB in [0, 1]) filled in turn."""
    from PIL import Image, ImageDraw

    im = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(im)
    for geom, color in layers:
        fill = tuple(int(round(255 * c)) for c in color)
        for poly in getattr(geom, "geoms", [geom]):
            draw.polygon([tuple(p) for p in np.asarray(poly.exterior.coords)], fill=fill)
    return np.asarray(im)


def _ellipse2(cx: float, cy: float, rx: float, ry: float, angle: float = 0.0):
    from shapely import affinity
    from shapely.geometry import Point

    return affinity.rotate(affinity.scale(Point(cx, cy).buffer(1.0, 64), rx, ry), angle)


def _limb2(points, width: float):
    from shapely.geometry import LineString

    return LineString(points).buffer(width / 2.0, 32)


def _union(*geoms):
    from shapely.ops import unary_union

    return unary_union(geoms)


def _image_case(name: str, object_name: str, image: np.ndarray, handles_px, pivot_px, sign: float, fraction: float,
                anchors_px, description: str, anchors_per_point: int = 2) -> OutsideCase:
    """Mesh the picture; the handles (image points) swing about ``pivot_px`` (counter-clockwise as seen,
    for ``sign`` = +1) so the first moves by ``fraction`` of the diagonal; anchors near ``anchors_px``."""
    mesh, mask = mesh_picture(image, object_name)
    to_mesh = pixel_frame(mask, mesh)
    V = mesh.V
    handles = _nearest(V, to_mesh(handles_px))
    targets = swing(V[handles], to_mesh([pivot_px])[0], (0.0, 0.0, sign), fraction * _diagonal(V))
    anchors = _nearest(V, to_mesh(anchors_px), k=anchors_per_point)
    return _case(name, "image", mesh, handles, targets, anchors, description, image=image)


def horse_image_cases() -> list[OutsideCase]:
    """scikit-image's horse silhouette (inverted: the horse is the foreground), dark bay: a front hoof back."""
    from skimage import data

    horse = np.pad(~data.horse(), 24)  # white margin: the outline closes inside the picture
    image = np.where(horse[..., None], np.array([92, 58, 36], np.uint8), np.uint8(255)).astype(np.uint8)
    o = 24
    return [_image_case(
        "horse_image_hoof_back", "horse", image,
        handles_px=[(286 + o, 312 + o)], pivot_px=(278 + o, 205 + o), sign=-1.0, fraction=0.07,
        anchors_px=[(62 + o, 311 + o), (125 + o, 304 + o), (256 + o, 309 + o)],
        description="the leading front hoof swung back about the elbow, the other three hooves held")]


def cat_image_cases() -> list[OutsideCase]:
    """A sitting cat seen from the side (ellipses, triangles for the ears, a curled tail): an ear up."""
    from shapely.geometry import Polygon

    body = _union(
        _ellipse2(232, 330, 105, 118, -10), _ellipse2(312, 178, 62, 58), _ellipse2(185, 395, 80, 62),
        _ellipse2(228, 452, 58, 14), _limb2([(300, 320), (306, 445)], 36), _ellipse2(320, 452, 28, 12),
        Polygon([(262, 150), (270, 78), (308, 128)]), Polygon([(312, 126), (372, 80), (362, 152)]),
        _limb2([(140, 430), (78, 410), (55, 340), (72, 270)], 26),
    )
    inner_ear = Polygon([(326, 128), (362, 96), (356, 140)])
    image = _draw((512, 512), [(body, (0.42, 0.4, 0.38)), (inner_ear, (0.8, 0.55, 0.55))])
    return [_image_case(
        "cat_image_ear_up", "cat", image,
        handles_px=[(372, 80)], pivot_px=(337, 139), sign=1.0, fraction=0.06,
        anchors_px=[(230, 466), (320, 464), (175, 455)],
        description="the front ear, leaning forward, turned about its base to stand upright")]


def figure_image_cases() -> list[OutsideCase]:
    """A standing person seen from the front (head, torso, arms, legs; shirt and trousers): a hand raised."""
    skin, shirt, trousers = (0.85, 0.65, 0.52), (0.25, 0.4, 0.7), (0.2, 0.2, 0.25)
    torso = _union(_ellipse2(256, 170, 62, 55), _ellipse2(256, 262, 52, 40)).convex_hull
    arms = [_limb2([(s * 56 + 256, 140), (s * 76 + 256, 240), (s * 84 + 256, 325)], 30) for s in (-1, 1)]
    hands = [_ellipse2(s * 86 + 256, 348, 14, 24) for s in (-1, 1)]
    legs = [_limb2([(s * 24 + 256, 280), (s * 28 + 256, 390), (s * 30 + 256, 468)], 40) for s in (-1, 1)]
    feet = [_ellipse2(s * 40 + 256, 478, 28, 12) for s in (-1, 1)]
    head = _union(_ellipse2(256, 72, 36, 44), _limb2([(256, 100), (256, 125)], 30))
    image = _draw((512, 512), [(_union(head, *hands), skin), (_union(torso, *arms), shirt), (_union(*legs, *feet), trousers)])
    return [_image_case(
        "figure_image_hand_raise", "person", image,
        handles_px=[(170, 371)], pivot_px=(200, 140), sign=-1.0, fraction=0.08,
        anchors_px=[(216, 489), (296, 489)],
        description="the arm on the left of the picture lifted sideways about the shoulder")]


def wrench_image_cases() -> list[OutsideCase]:
    """An open-end wrench lying diagonally (handle, jaw head, ring end): the head pulled out, a longer wrench."""
    from shapely import affinity
    from shapely.geometry import box as rect

    a = np.array([370.0, 150.0]) - np.array([130.0, 390.0])
    u = a / np.linalg.norm(a)
    angle = float(np.degrees(np.arctan2(u[1], u[0])))
    head_c = np.array([370.0, 150.0]) + 18 * u
    slot = affinity.rotate(rect(head_c[0], head_c[1] - 21, head_c[0] + 90, head_c[1] + 21), angle, origin=tuple(head_c))
    head = _ellipse2(head_c[0], head_c[1], 52, 52).difference(slot)
    wrench = _union(_limb2([(130, 390), (370, 150)], 36), head, _ellipse2(118, 402, 36, 36))
    image = _draw((512, 512), [(wrench, (0.5, 0.52, 0.56))])
    n = np.array([-u[1], u[0]])
    jaws = [tuple(head_c + 46 * u + s * 34 * n) for s in (1, -1)]
    mesh, mask = mesh_picture(image, "wrench")
    to_mesh = pixel_frame(mask, mesh)
    V = mesh.V
    handles = _nearest(V, to_mesh(jaws))
    along = to_mesh([tuple(u + 256)])[0] - to_mesh([(256, 256)])[0]
    targets = V[handles] + 0.07 * _diagonal(V) * along / np.linalg.norm(along)
    anchors = _nearest(V, to_mesh([tuple(np.array([118.0, 402.0]) - 30 * u)]), k=3)
    return [_case("wrench_image_head_out", "image", mesh, handles, targets, anchors,
                  "both jaw tips pulled out along the handle (a longer wrench), the ring end held", image=image)]


def fish_image_cases() -> list[OutsideCase]:
    """A goldfish seen from the side (oval body, forked tail, fins): the tail swung up."""
    from shapely.geometry import Polygon

    body = _union(_ellipse2(260, 256, 150, 72), Polygon([(125, 256), (30, 176), (62, 256), (30, 336)]),
                  Polygon([(205, 196), (270, 140), (315, 195)]), Polygon([(235, 318), (262, 362), (288, 316)]))
    fins = _union(Polygon([(215, 193), (270, 150), (305, 193)]), Polygon([(125, 256), (38, 185), (68, 256), (38, 327)]))
    image = _draw((512, 512), [(body, (0.95, 0.55, 0.15)), (fins, (0.85, 0.35, 0.1))])
    return [_image_case(
        "fish_image_tail_up", "goldfish", image,
        handles_px=[(30, 176), (30, 336)], pivot_px=(125, 256), sign=-1.0, fraction=0.07,
        anchors_px=[(408, 256), (300, 256), (300, 190)], anchors_per_point=1,
        description="both tips of the forked tail swung up about the tail's root, the head held")]


def bird_image_cases() -> list[OutsideCase]:
    """A songbird seen from the side (body, head, beak, a wing, tail, thin legs): the head tipped up."""
    from shapely.geometry import Polygon

    body = _union(_ellipse2(250, 262, 96, 58, -10), _ellipse2(340, 204, 40, 38), _limb2([(300, 240), (330, 215)], 50),
                  Polygon([(372, 190), (428, 204), (372, 218)]), Polygon([(170, 250), (66, 222), (76, 282), (170, 292)]),
                  _limb2([(240, 310), (236, 384)], 9), _limb2([(276, 310), (281, 384)], 9),
                  _ellipse2(236, 388, 18, 6), _ellipse2(283, 388, 18, 6))
    wing = _ellipse2(236, 250, 78, 30, 12)
    image = _draw((512, 512), [(body, (0.55, 0.35, 0.25)), (wing, (0.3, 0.22, 0.18))])
    return [_image_case(
        "bird_image_head_up", "sparrow", image,
        handles_px=[(428, 204)], pivot_px=(318, 232), sign=1.0, fraction=0.06,
        anchors_px=[(236, 390), (283, 390)],
        description="the head and beak tipped up about the neck, the feet held")]


def giraffe_image_cases() -> list[OutsideCase]:
    """A giraffe seen from the side (body, four long legs, a long neck, head with horns, tail): the head lowered."""
    legs = [_limb2([(x0, 270), (x1, 446)], 20) for x0, x1 in ((148, 144), (182, 188), (282, 278), (314, 320))]
    hooves = [_ellipse2(x, 448, 13, 7) for x in (144, 188, 278, 320)]
    neck = _limb2([(300, 228), (382, 96)], 38)
    head = _union(_ellipse2(402, 82, 40, 19, 18), _limb2([(390, 66), (384, 42)], 7), _limb2([(402, 66), (400, 42)], 7))
    body = _union(_ellipse2(232, 244, 108, 50, -6), neck, head, _limb2([(126, 232), (104, 320)], 7), *legs, *hooves)
    image = _draw((512, 512), [(body, (0.86, 0.64, 0.3))])
    return [_image_case(
        "giraffe_image_head_down", "giraffe", image,
        handles_px=[(440, 96)], pivot_px=(300, 228), sign=-1.0, fraction=0.07,
        anchors_px=[(144, 452), (188, 452), (278, 452), (320, 452)], anchors_per_point=1,
        description="the neck and head swung forward and down about the shoulders, the four hooves held")]


def guitar_image_cases() -> list[OutsideCase]:
    """An acoustic guitar standing upright (two-lobed body, neck, headstock): the neck leaned to one side."""
    body = _union(_ellipse2(256, 362, 96, 92), _ellipse2(256, 252, 72, 66), _limb2([(256, 200), (256, 76)], 26),
                  _ellipse2(256, 52, 20, 34))
    guard = _ellipse2(286, 300, 26, 34, -20)
    image = _draw((512, 512), [(body, (0.78, 0.52, 0.25)), (guard, (0.25, 0.15, 0.1))])
    return [_image_case(
        "guitar_image_neck_lean", "guitar", image,
        handles_px=[(256, 19)], pivot_px=(256, 196), sign=1.0, fraction=0.06,
        anchors_px=[(256, 452), (200, 430), (312, 430)], anchors_per_point=1,
        description="the neck and headstock leaned left about the neck's joint, the bottom of the body held")]


def lizard_image_cases() -> list[OutsideCase]:
    """A lizard seen from above (body, head, four bent legs, a long tail): the tail swung to one side."""
    legs = [_limb2([(x0, y0), (x1, y1), (x2, y2)], 12) for (x0, y0), (x1, y1), (x2, y2) in (
        ((300, 246), (322, 196), (348, 184)), ((300, 266), (322, 316), (348, 328)),
        ((210, 246), (192, 196), (166, 184)), ((210, 266), (192, 316), (166, 328)))]
    body = _union(_ellipse2(256, 256, 82, 30), _ellipse2(356, 256, 36, 22), _limb2([(190, 256), (120, 250), (56, 226)], 16),
                  *legs)
    image = _draw((512, 512), [(body, (0.35, 0.55, 0.3))])
    return [_image_case(
        "lizard_image_tail_swing", "lizard", image,
        handles_px=[(50, 224)], pivot_px=(186, 256), sign=-1.0, fraction=0.08,
        anchors_px=[(348, 184), (348, 328), (166, 184), (166, 328)], anchors_per_point=1,
        description="the tail swung sideways about its root, the four feet held")]


def elephant_image_cases() -> list[OutsideCase]:
    """An elephant seen from the side (body, four thick legs, head, ear, trunk, tail): the trunk raised."""
    legs = [_limb2([(x, 280), (x, 420)], 42) for x in (150, 200, 282, 326)]
    body = _union(_ellipse2(236, 236, 122, 78), _ellipse2(356, 196, 56, 54), _limb2([(392, 220), (418, 292), (408, 366)], 26),
                  _limb2([(116, 226), (100, 300)], 7), *legs)
    ear = _ellipse2(334, 204, 34, 50, 8)
    image = _draw((512, 512), [(body, (0.55, 0.55, 0.58)), (ear, (0.45, 0.45, 0.5))])
    return [_image_case(
        "elephant_image_trunk_up", "elephant", image,
        handles_px=[(408, 378)], pivot_px=(396, 228), sign=1.0, fraction=0.08,
        anchors_px=[(150, 440), (200, 440), (282, 440), (326, 440)], anchors_per_point=1,
        description="the trunk swung forward and up about its root, the four feet held")]


# ----------------------------------------------------------------------------------------------
# All cases, on disk


BUILDERS_3D = (quadruped_cases, rabbit_cases, figure_cases, hammer_cases, cactus_cases, scan_cases)
BUILDERS_2D = (horse_image_cases, cat_image_cases, figure_image_cases, wrench_image_cases, fish_image_cases,
               bird_image_cases, giraffe_image_cases, guitar_image_cases, lizard_image_cases, elephant_image_cases)


def outside_cases(dim: str) -> list[OutsideCase]:
    """Every case of dimension ``dim`` ("3d", "2d" or "both"), built deterministically (fixed seeds)."""
    builders = {"3d": BUILDERS_3D, "2d": BUILDERS_2D, "both": BUILDERS_3D + BUILDERS_2D}
    if dim not in builders:
        raise ValueError(f"dim must be '3d', '2d' or 'both', got {dim!r}")
    return [case for build in builders[dim] for case in build()]


def write_case(case: OutsideCase, folder: str | os.PathLike) -> dict:
    """Write ``folder/NAME/`` (mesh.obj with its colours or texture, edit.json, metadata.json, and for 2D the
    picture.png it was meshed from) and return the case's entry of the index."""
    from PIL import Image

    d = Path(folder) / case.name
    save_obj(case.mesh, d / "mesh.obj")
    write_edit_json(case.edit, case.mesh, d / "edit.json")
    if case.image is not None:
        Image.fromarray(case.image).save(d / "picture.png")
    frac = case.displacement_fractions()
    entry = {
        "name": case.name,
        "kind": case.kind,
        "dim": case.dim,
        "object_name": case.mesh.object_name,
        "description": case.description,
        "mesh": f"{case.name}/mesh.obj",
        "edit": f"{case.name}/edit.json",
        "vertices": int(len(case.mesh.V)),
        "faces": int(len(case.mesh.F)),
        "colors": "texture" if case.mesh.has_texture else ("vertex" if case.mesh.colors is not None else "none"),
        "handles": int(len(case.edit.handle_ids)),
        "anchors": int(len(case.edit.anchor_ids)),
        "displacement_fraction": [round(float(f), 4) for f in frac],
    }
    (d / "metadata.json").write_text(json.dumps({"object_name": case.mesh.object_name, **entry}, indent=2) + "\n")
    return entry


def write_cases(folder: str | os.PathLike, dim: str) -> list[dict]:
    """Build :func:`outside_cases` of ``dim`` and write each to ``folder/NAME/`` plus ``folder/cases.json``."""
    folder = Path(folder)
    entries = [write_case(case, folder) for case in outside_cases(dim)]
    (folder / "cases.json").write_text(json.dumps({"cases": entries}, indent=2) + "\n")
    return entries
