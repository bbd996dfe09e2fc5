"""Image to textured planar mesh (paper Sec. 4.1 and supplementary B), and benchmark-style edits.

APAP-Bench 2D meshes are built from a foreground mask: pixels sampled on the main contour and inside
it are triangulated by a constrained Delaunay triangulation whose boundary follows the contour, and the
image itself is the texture. Here:

    mask        alpha channel, else "object on a near-white background", else a mask file; cleaned to
                one solid component (largest component, holes filled, specks removed; ``keep_holes``
                keeps the holes, as extra boundary loops of the mesh)
    h           sampling spacing chosen so that the mesh has about ``n_vertices`` vertices
    contour     the 0.5 iso-line of the (slightly blurred) mask, resampled every h along its length
    interior    a hexagonal lattice of spacing h, kept at least h/2 inside the mask
    triangles   Triangle's quality conforming Delaunay triangulation ('pq<min_angle>a<max_area>')

The mesh lies in z = 0 with x to the right and y up (the picture reads upright from +z), UVs are pixel
coordinates over the image size (OBJ convention: v = 0 at the bottom row), and it is normalised to the
unit cube like every mesh; ``mesh.normalization.to_input`` maps it back to pixel coordinates
(x = column + 0.5, y = H - row - 0.5).

Edit suggestion follows supplementary B ("Handle and Anchor Assignment"): handles on the boundary,
dragged outward, and the anchor at the vertex nearest the centre of mass.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apap_mi.edit import DEFAULT_REGION_RADIUS, Edit
from apap_mi.geometry.mesh import Mesh, MeshError, double_areas, face_components, normalize


@dataclass(frozen=True)
class Mesh2DConfig:
    """How an image becomes a 2D mesh."""

    n_vertices: int = 1000
    """Target vertex count; sets the spacing h of the contour and interior samples (the result is close)."""
    min_angle: float = 30.0
    """Minimum triangle angle in degrees (Triangle's 'q'); Triangle guarantees it up to about 33 degrees,
    except next to input corners that are themselves sharper."""
    max_area_factor: float = 1.5
    """Largest triangle area allowed, in units of the equilateral triangle of side h."""
    white_threshold: float = 0.92
    """Without alpha, a pixel is background when all of its channels exceed this value (photos on white)."""
    alpha_threshold: float = 0.5
    """With alpha, a pixel is foreground when its alpha exceeds this value."""
    min_speck_fraction: float = 0.001
    """Foreground and background islands smaller than this fraction of the image are removed."""
    keep_holes: bool = False
    """Keep holes of the mask (larger than the speck size) as holes of the mesh. The benchmark meshes follow
    the main contour only, so holes are filled by default."""
    opening_radius: int = 1
    """Radius in pixels of the morphological opening that cuts one-pixel bridges and hairs off the mask."""
    contour_sigma: float = 1.0
    """Gaussian blur (pixels) of the mask before taking its 0.5 iso-line: a smooth, sub-pixel outline."""
    pad_texture: bool = True
    """Fill texture pixels outside the mask with the nearest foreground colour, so texture filtering at the
    silhouette does not bleed the background into the object."""

    def __post_init__(self) -> None:
        if self.n_vertices < 16:
            raise ValueError(f"n_vertices must be at least 16, got {self.n_vertices}")
        if not 0.0 < self.min_angle <= 34.0:
            raise ValueError(
                f"min_angle must lie in (0, 34] degrees (Triangle may not terminate above ~33.8), got {self.min_angle}"
            )
        if self.max_area_factor <= 0:
            raise ValueError(f"max_area_factor must be positive, got {self.max_area_factor}")


# ----------------------------------------------------------------------------------------------
# Images and masks


def read_image(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W, 3) float32 RGB in [0, 1] and (H, W) float32 alpha in [0, 1] (None without alpha)."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    with Image.open(path) as im:
        has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
        rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
    return rgba[..., :3].copy(), (rgba[..., 3].copy() if has_alpha else None)


def read_mask(path: str | os.PathLike, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool from a mask image (white or any value above half = foreground), checked against ``shape``."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mask not found: {path}")
    with Image.open(path) as im:
        m = np.asarray(im.convert("L"), dtype=np.float32) / 255.0
    if m.shape != tuple(shape):
        raise ValueError(f"mask {path} is {m.shape[1]}x{m.shape[0]} but the image is {shape[1]}x{shape[0]}; give a mask of the image's size")
    return m > 0.5


def raw_foreground(rgb: np.ndarray, alpha: np.ndarray | None, config: Mesh2DConfig) -> tuple[np.ndarray, str]:
    """(H, W) bool foreground before cleaning, and which cue gave it ("alpha" or "white background").

    An alpha channel that is (nearly) everywhere opaque carries no mask; the background cue is used then.
    """
    if alpha is not None and (alpha <= config.alpha_threshold).mean() > config.min_speck_fraction:
        return alpha > config.alpha_threshold, "alpha"
    return ~np.all(rgb > config.white_threshold, axis=-1), "white background"


def clean_mask(mask: np.ndarray, config: Mesh2DConfig) -> np.ndarray:
    """One foreground component: opening, largest component, holes filled (all, or with ``keep_holes``
    only those smaller than the speck size), specks removed.

    Args:
        mask: (H, W) bool.
    Returns:
        (H, W) bool; raises if nothing is left.
    """
    from scipy import ndimage
    from skimage import morphology

    m = np.asarray(mask, dtype=bool)
    if config.opening_radius > 0:
        m = ndimage.binary_opening(m, structure=morphology.disk(config.opening_radius).astype(bool))
    labels, n = ndimage.label(m)
    if n == 0:
        raise MeshError(
            "the foreground mask is empty: the image has no transparent pixels and no non-white object; "
            "give a mask file or an image with an alpha channel"
        )
    sizes = np.bincount(labels.ravel())[1:]
    m = labels == (1 + int(np.argmax(sizes)))
    filled = ndimage.binary_fill_holes(m)
    if config.keep_holes:
        holes, n_holes = ndimage.label(filled & ~m)
        small = np.flatnonzero(np.bincount(holes.ravel())[1:] < config.min_speck_fraction * m.size) + 1
        m = m | np.isin(holes, small)
    else:
        m = filled
    if m.sum() < max(16, config.min_speck_fraction * m.size):
        raise MeshError(f"the foreground object covers only {int(m.sum())} pixels; it is too small to mesh")
    if m[0, :].all() and m[-1, :].all() and m[:, 0].all() and m[:, -1].all():
        raise MeshError("the foreground mask covers the whole image border; the background was not found")
    return m


def foreground_mask(rgb: np.ndarray, alpha: np.ndarray | None, config: Mesh2DConfig) -> tuple[np.ndarray, str]:
    """Cleaned (H, W) bool foreground and the cue used."""
    raw, cue = raw_foreground(rgb, alpha, config)
    return clean_mask(raw, config), cue


# ----------------------------------------------------------------------------------------------
# Sampling and triangulation (pixel frame: x = column + 0.5, y = row + 0.5, i.e. y points down)


def sample_spacing(mask: np.ndarray, n_vertices: int) -> float:
    """Spacing h (pixels) at which contour + hexagonal interior sampling gives about ``n_vertices``.

    A hexagonal lattice of spacing h holds 2 / (sqrt(3) h^2) points per unit area and the contour P / h, so
    h solves (2A / sqrt(3)) s^2 + P s - N = 0 for s = 1 / h, with A the area and P the perimeter (pixels).
    """
    from skimage.measure import perimeter

    A = float(mask.sum())
    P = float(perimeter(mask))
    a = 2.0 * A / np.sqrt(3.0)
    s = (-P + np.sqrt(P * P + 4.0 * a * n_vertices)) / (2.0 * a)
    return max(1.0, 1.0 / s)


def _resample_closed(C: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) points evenly spaced by arc length along the closed polyline C (C[0] == C[-1])."""
    seg = np.linalg.norm(np.diff(C, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(n) * (s[-1] / n)
    return np.stack([np.interp(t, s, C[:, 0]), np.interp(t, s, C[:, 1])], axis=1)


def rings_are_simple(rings: list[np.ndarray]) -> bool:
    """True when no two edges of the closed polygons ``rings`` (each (n_i, 2)) cross or touch, except
    consecutive edges of one ring at their shared vertex."""
    starts = np.cumsum([0] + [len(r) for r in rings])
    ia = np.concatenate([np.arange(a, b) for a, b in zip(starts[:-1], starts[1:])])
    ib = np.concatenate([np.roll(np.arange(a, b), -1) for a, b in zip(starts[:-1], starts[1:])])
    X = np.concatenate(rings)

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    def on_segment(p, q, r):  # r collinear with p-q: does it lie within the segment's box?
        lo, hi = np.minimum(p, q), np.maximum(p, q)
        return np.all((r >= lo) & (r <= hi), axis=-1)

    i, j = np.triu_indices(len(ia), k=1)
    share = (ia[i] == ia[j]) | (ia[i] == ib[j]) | (ib[i] == ia[j]) | (ib[i] == ib[j])
    i, j = i[~share], j[~share]
    A, B, C, D = X[ia[i]], X[ib[i]], X[ia[j]], X[ib[j]]
    d1, d2, d3, d4 = orient(A, B, C), orient(A, B, D), orient(C, D, A), orient(C, D, B)
    cross = (d1 * d2 < 0) & (d3 * d4 < 0)
    touch = ((d1 == 0) & on_segment(A, B, C)) | ((d2 == 0) & on_segment(A, B, D))
    touch |= ((d3 == 0) & on_segment(C, D, A)) | ((d4 == 0) & on_segment(C, D, B))
    return not bool(np.any(cross | touch))


def polygon_is_simple(P: np.ndarray) -> bool:
    """True when no two non-adjacent edges of the closed polygon P (n, 2) cross or touch."""
    return rings_are_simple([P])


def _signed_area(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def outline_rings(mask: np.ndarray, h: float, sigma: float, min_hole_area: float = np.inf) -> list[np.ndarray]:
    """Closed outlines of the mask (pixel frame, no repeated end point), a vertex every ~h pixels.

    The first ring is the outer contour; the others are holes of at least ``min_hole_area`` pixels (none by
    default). The spacing is halved until the resampled rings neither cross themselves nor each other
    (narrow gaps or spikes).
    """
    from skimage.filters import gaussian
    from skimage.measure import find_contours

    field = np.pad(mask.astype(np.float64), 2)  # the outline closes even where the object touches the border
    if sigma > 0:
        field = gaussian(field, sigma=sigma)
    # (row, col) of the padded array -> (x, y) of the pixel frame
    contours = [c[:, ::-1] - 2.0 + 0.5 for c in find_contours(field, 0.5) if len(c) > 3 and np.allclose(c[0], c[-1])]
    if not contours:
        raise MeshError("no closed outline found around the foreground mask")
    areas = np.array([abs(_signed_area(c)) for c in contours])
    order = np.argsort(-areas)
    chosen = [contours[order[0]]] + [contours[k] for k in order[1:] if areas[k] >= min_hole_area]
    step = h
    while step >= 0.25:
        rings = []
        for C in chosen:
            length = float(np.linalg.norm(np.diff(C, axis=0), axis=1).sum())
            rings.append(_resample_closed(C, max(8, int(round(length / step)))))
        if rings_are_simple(rings):
            return rings
        step *= 0.5
    raise MeshError("the object's outline crosses itself at every sampling density; smooth or dilate the mask")


def interior_samples(mask: np.ndarray, rings: list[np.ndarray], h: float) -> np.ndarray:
    """(I, 2) hexagonal lattice points of spacing h inside the outer ring, outside the holes, and at least
    h/2 from the mask's edge."""
    from matplotlib.path import Path as MplPath
    from scipy import ndimage

    H, W = mask.shape
    dist = ndimage.distance_transform_edt(mask)
    dy = h * np.sqrt(3.0) / 2.0
    rows = [np.stack(np.broadcast_arrays(np.arange((k % 2) * h / 2, W, h), y), axis=1)
            for k, y in enumerate(np.arange(dy / 2, H, dy))]
    if not rows:
        return np.zeros((0, 2))
    X = np.concatenate(rows)  # alternate rows shifted by h/2: a hexagonal lattice
    ri = np.clip(X[:, 1].astype(int), 0, H - 1)
    ci = np.clip(X[:, 0].astype(int), 0, W - 1)
    X = X[dist[ri, ci] >= 0.5 * h + 1.0]
    if len(X) == 0:
        return X
    keep = MplPath(rings[0]).contains_points(X, radius=-1e-9)
    for hole in rings[1:]:
        keep &= ~MplPath(hole).contains_points(X)
    return X[keep]


def _point_inside(ring: np.ndarray) -> np.ndarray:
    """A point strictly inside the closed polygon ``ring`` (a hole seed for Triangle)."""
    from matplotlib.path import Path as MplPath

    lo, hi = ring.min(axis=0), ring.max(axis=0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 41)[1:-1], np.linspace(lo[1], hi[1], 41)[1:-1]), -1).reshape(-1, 2)
    g = g[MplPath(ring).contains_points(g)]
    if len(g) == 0:
        return ring.mean(axis=0)
    edge_a, edge_b = ring, np.roll(ring, -1, axis=0)  # the grid point farthest from the ring's edges
    d = edge_b - edge_a
    t = np.clip(np.einsum("pek,ek->pe", g[:, None] - edge_a[None], d) / np.einsum("ek,ek->e", d, d), 0, 1)
    dist = np.linalg.norm(g[:, None] - (edge_a[None] + t[..., None] * d[None]), axis=-1).min(axis=1)
    return g[int(np.argmax(dist))]


def triangulate_outline(rings: list[np.ndarray], interior: np.ndarray, h: float, config: Mesh2DConfig) -> tuple[np.ndarray, np.ndarray]:
    """Quality constrained Delaunay triangulation of the outline (and its holes) with interior points.

    Args:
        rings: closed polygons (n_i, 2), y up; the first is the outline, the others are holes.
        interior: (I, 2) points inside, y up.
    Returns:
        X (N, 2) vertex positions (the rings' points first) and F (F, 3) counter-clockwise triangles.
    """
    import triangle

    starts = np.cumsum([0] + [len(r) for r in rings])
    seg = np.concatenate([np.stack([np.arange(a, b), np.roll(np.arange(a, b), -1)], 1) for a, b in zip(starts[:-1], starts[1:])])
    pts = np.concatenate([*rings, interior]) if len(interior) else np.concatenate(rings)
    data = {"vertices": pts, "segments": seg}
    if len(rings) > 1:
        data["holes"] = np.stack([_point_inside(r) for r in rings[1:]])
    max_area = config.max_area_factor * np.sqrt(3.0) / 4.0 * h * h
    # p: keep the rings as segments (and drop everything outside the outline and inside holes);
    # q: minimum angle; a: maximum area; Q: quiet
    out = triangle.triangulate(data, f"pq{config.min_angle:g}a{max_area:.9g}Q")
    X, F = np.asarray(out["vertices"], dtype=np.float64), np.asarray(out["triangles"], dtype=np.int64)
    used = np.zeros(len(X), dtype=bool)
    used[F.ravel()] = True
    if not used.all():  # a lattice point Triangle left outside: drop it and renumber
        remap = np.cumsum(used) - 1
        X, F = X[used], remap[F]
    e1, e2 = X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    F[cw] = F[cw][:, [0, 2, 1]]
    return X, F


def triangle_angles(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F, 3) interior angles in degrees, angle k at corner F[:, k]."""
    out = np.empty(F.shape)
    for k in range(3):
        a, b, c = V[F[:, k]], V[F[:, (k + 1) % 3]], V[F[:, (k + 2) % 3]]
        u, w = b - a, c - a
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        out[:, k] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


def _pad_with_nearest(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    _, (ri, ci) = ndimage.distance_transform_edt(~mask, return_indices=True)
    return rgb[ri, ci]


# ----------------------------------------------------------------------------------------------
# The pipeline


def mesh_from_mask(
    rgb: np.ndarray,
    mask: np.ndarray,
    config: Mesh2DConfig = Mesh2DConfig(),
    name: str = "mesh",
    object_name: str | None = None,
) -> Mesh:
    """Textured planar mesh of the foreground ``mask`` (H, W) bool over the image ``rgb`` (H, W, 3).

    The mask is used as given (clean it first with :func:`clean_mask`). Returns a normalised :class:`Mesh`
    whose ``normalization.to_input`` gives pixel coordinates (x = column + 0.5, y = H - row - 0.5).
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"mask {mask.shape} and image {rgb.shape[:2]} differ in size")
    H, W = mask.shape
    h = sample_spacing(mask, config.n_vertices)
    min_hole = config.min_speck_fraction * mask.size if config.keep_holes else np.inf
    rings = outline_rings(mask, h, config.contour_sigma, min_hole)
    inner = interior_samples(mask, rings, h)
    flip, shift = np.array([1.0, -1.0]), np.array([0.0, float(H)])  # pixel frame (y down) -> y up
    X, F = triangulate_outline([r * flip + shift for r in rings], inner * flip + shift, h, config)
    labels = face_components(F, len(X))
    if labels.max() > 0:
        raise MeshError("the triangulation of the outline fell apart into several pieces; check the mask")
    V = np.concatenate([X, np.zeros((len(X), 1))], axis=1)
    TC = X / np.array([W, H], dtype=np.float64)  # y up / H is already the OBJ v (0 at the bottom row)
    texture = _pad_with_nearest(rgb, mask) if config.pad_texture else rgb
    mesh = Mesh(V=V, F=F, TC=TC, FTC=F.copy(), texture=texture, name=name, object_name=object_name,
                log=[f"{len(V)} vertices, {len(F)} triangles, spacing {h:.2f} px"
                     + (f", {len(rings) - 1} holes" if len(rings) > 1 else "")])
    return normalize(mesh)


def image_to_mesh(
    image_path: str | os.PathLike,
    mask_path: str | os.PathLike | None = None,
    config: Mesh2DConfig = Mesh2DConfig(),
    object_name: str | None = None,
) -> tuple[Mesh, np.ndarray]:
    """Read an image (and optionally its mask), build the textured 2D mesh; returns (mesh, cleaned mask)."""
    image_path = Path(image_path)
    rgb, alpha = read_image(image_path)
    if mask_path is not None:
        mask, cue = clean_mask(read_mask(mask_path, rgb.shape[:2]), config), f"mask file {Path(mask_path).name}"
    else:
        mask, cue = foreground_mask(rgb, alpha, config)
    if object_name is None:
        object_name = image_path.stem.replace("_", " ")
    mesh = mesh_from_mask(rgb, mask, config, name=image_path.stem, object_name=object_name)
    mesh.log.insert(0, f"foreground from {cue}")
    return mesh, mask


# ----------------------------------------------------------------------------------------------
# Edit suggestion (supplementary B)


@dataclass(frozen=True)
class EditSuggestionConfig:
    """How benchmark-style edits are proposed on a 2D mesh."""

    magnitude: tuple[float, float] = (0.1, 0.2)
    """Range of handle displacement lengths |D_h| in normalised units, drawn uniformly per edit."""
    radial_weight: float = 0.5
    """Direction = outward normal + this weight x direction away from the anchor (normalised): outward drags
    that enlarge or stretch the silhouette, as the benchmark's annotators chose."""
    normal_window: float = 0.05
    """Half-width of the arc (fraction of the perimeter) over which the outline normal is averaged."""
    region_radius: float = DEFAULT_REGION_RADIUS
    """r of the region handles and anchors (normalised units), stored with each edit."""
    seed: int = 0
    """Seed of the random start along the outline and of the magnitudes."""


def boundary_loop(F: np.ndarray) -> np.ndarray:
    """(B,) vertex indices of the longest boundary loop, ordered along it."""
    import igl

    L = np.asarray(igl.boundary_loop(np.ascontiguousarray(F, dtype=np.int64)), dtype=np.int64)
    if len(L) < 3:
        raise MeshError("the mesh has no boundary loop; edits on the outline need a 2D mesh with a border")
    return L


def center_of_mass_vertex(V: np.ndarray, F: np.ndarray) -> int:
    """Index of the vertex nearest the area-weighted centre of mass of the surface."""
    w = double_areas(V, F)
    c = (w[:, None] * V[F].mean(axis=1)).sum(axis=0) / w.sum()
    return int(np.argmin(np.linalg.norm(V - c, axis=1)))


def suggest_edits(mesh: Mesh, k: int, config: EditSuggestionConfig = EditSuggestionConfig()) -> list[Edit]:
    """``k`` single-handle edits of a planar mesh, handles spread evenly by arc length along the outline.

    Each handle moves outward (averaged outline normal plus ``radial_weight`` times the direction away from
    the anchor) by a length drawn from ``config.magnitude``: T_h = V_h + D_h. The anchor is the vertex
    nearest the centre of mass, T_a = V_a, shared by all edits. Units and indices are the mesh's.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if not mesh.is_planar:
        raise MeshError("edit suggestion works on planar (2D) meshes; this mesh is not in z = 0")
    V, F = mesh.V, mesh.F
    L = boundary_loop(F)
    if k > len(L):
        raise ValueError(f"asked for {k} edits but the outline has only {len(L)} vertices")
    P = V[L, :2]
    if _signed_area(P) < 0:  # walk counter-clockwise so the outward normal is the edge direction turned right
        L, P = L[::-1], P[::-1]
    edge = np.roll(P, -1, axis=0) - P
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(edge, axis=1))])
    perim = s[-1]
    s = s[:-1]
    n_edge = np.stack([edge[:, 1], -edge[:, 0]], axis=1)  # length-weighted outward normals
    mid = s + 0.5 * np.linalg.norm(edge, axis=1)

    rng = np.random.default_rng(config.seed)
    a = center_of_mass_vertex(V, F)
    t0 = rng.uniform(0.0, perim)
    edits = []
    for i in range(k):
        t = (t0 + i * perim / k) % perim
        j = int(np.argmin(np.abs((s - t + perim / 2) % perim - perim / 2)))
        near = np.abs((mid - s[j] + perim / 2) % perim - perim / 2) <= config.normal_window * perim
        n = n_edge[near].sum(axis=0)
        n = n / (np.linalg.norm(n) or 1.0)
        r = P[j] - V[a, :2]
        r = r / (np.linalg.norm(r) or 1.0)
        d = n + config.radial_weight * r
        d = d / (np.linalg.norm(d) or 1.0)
        length = rng.uniform(*config.magnitude)
        h = int(L[j])
        target = V[h].copy()
        target[:2] += length * d
        edits.append(Edit([h], target[None], [a], V[a][None], config.region_radius).validate(len(V)))
    return edits
