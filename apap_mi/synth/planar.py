"""2D versions of APAP-Synth objects: a side view turned into a textured planar mesh in z = 0.

The side view is the project's 2D rig: camera on +z looking along -z, +y up, orthographic, unlit part
colours. By default the view is rendered and meshed by the project's image-to-mesh pipeline
(:mod:`apap_mi.mesh2d`, holes kept), exactly as a picture of a real object would be. The alternative
"silhouette" method triangulates the exact outline, the union of the projected front-facing
triangles (shapely), resampled evenly and filled by a quality constrained Delaunay triangulation
(Shewchuk's Triangle, minimum angle 30 degrees), holes included; it keeps sharp corners but is slower.
Either way the texture is the view's flat part colours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apap_mi.geometry.mesh import Mesh, Normalization
from apap_mi.synth.raster import Window, rasterize

MIN_ANGLE = 30.0
"""Minimum triangle angle (degrees) asked of Triangle."""


@dataclass(frozen=True)
class PlanarConfig:
    """How a side view becomes a 2D mesh."""

    method: str = "image"
    """"image": render the side view and run the image-to-mesh pipeline (:mod:`apap_mi.mesh2d`) on it,
    as a photographed object would be (outline traced from pixels, holes kept); "silhouette":
    triangulate the exact outline of the projected triangles (sharp corners, slower)."""
    n_vertices: int = 3000
    """Aimed-at vertex count; the outline spacing and the largest triangle area follow from it."""
    texture_resolution: int = 512
    """Side of the square texture image (pixels)."""
    min_hole_area: float = 1e-4
    """"silhouette" method: holes smaller than this (normalised units squared) are filled."""


def silhouette_polygon(V: np.ndarray, F: np.ndarray):
    """The shapely polygon of the xy projection of a closed mesh (V, 3), (F, 3): the largest piece.

    Only front-facing triangles (normal towards +z) are needed: every point inside a closed surface's
    silhouette is covered by one.
    """
    import shapely

    T = V[F][:, :, :2]
    cross = (T[:, 1, 0] - T[:, 0, 0]) * (T[:, 2, 1] - T[:, 0, 1]) - (T[:, 1, 1] - T[:, 0, 1]) * (T[:, 2, 0] - T[:, 0, 0])
    front = cross > 1e-14 if not np.allclose(V[:, 2], 0) else np.abs(cross) > 1e-14
    if not front.any():
        raise ValueError("the mesh has no triangle facing the camera: is it empty or seen edge-on?")
    union = shapely.union_all(shapely.polygons(T[front]))
    # A closing by a tiny radius removes slits between triangles that rounding left open.
    eps = 1e-5 * float(np.ptp(V[:, :2]))
    union = union.buffer(eps, join_style="mitre").buffer(-eps, join_style="mitre")
    if union.geom_type == "MultiPolygon":
        union = max(union.geoms, key=lambda g: g.area)
    return union


def _rings(poly, spacing: float, min_hole_area: float):
    """Evenly resampled exterior and hole rings as (N_i, 2) arrays (closing point dropped)."""
    import shapely

    poly = shapely.Polygon(poly.exterior, [h for h in poly.interiors if shapely.Polygon(h).area >= min_hole_area])
    poly = poly.simplify(0.05 * spacing)  # drop the union's near-collinear vertices before resampling
    rings = [poly.exterior] + list(poly.interiors)
    out = []
    for ring in rings:
        # keep the ring's corners (silhouette corners are where handles sit) and split long sides
        P = np.asarray(ring.coords)[:-1]
        seg = np.roll(P, -1, axis=0) - P
        pts = []
        for p, d in zip(P, seg):
            k = max(int(np.ceil(np.linalg.norm(d) / spacing)), 1)
            pts.append(p + np.outer(np.arange(k) / k, d))
        out.append(np.concatenate(pts))
    return out, poly


def triangulate_polygon(poly, n_vertices: int, min_hole_area: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Quality triangulation of a shapely polygon with holes: V (V, 2), F (F, 3) counter-clockwise."""
    import shapely
    import triangle

    spacing = float(np.sqrt(2.0 * poly.area / (np.sqrt(3.0) * n_vertices)))
    rings, poly = _rings(poly, spacing, min_hole_area)
    verts, segs, holes = [], [], []
    offset = 0
    for k, R in enumerate(rings):
        n = len(R)
        verts.append(R)
        segs.append(offset + np.column_stack([np.arange(n), (np.arange(n) + 1) % n]))
        offset += n
        if k > 0:
            holes.append(np.asarray(shapely.Polygon(R).representative_point().coords[0]))
    data = {"vertices": np.concatenate(verts), "segments": np.concatenate(segs)}
    if holes:
        data["holes"] = np.asarray(holes)
    max_area = 1.5 * np.sqrt(3.0) / 4.0 * spacing**2
    out = triangle.triangulate(data, f"pq{MIN_ANGLE:g}a{max_area:.10f}")
    V, F = np.asarray(out["vertices"], dtype=np.float64), np.asarray(out["triangles"], dtype=np.int64)
    # counter-clockwise seen from +z, so normals face the camera
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cw = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0]) < 0
    F[cw] = F[cw][:, ::-1]
    return V, F


def side_view_image(mesh: Mesh, window: Window, resolution: int, labels: np.ndarray | None = None):
    """Unlit part-colour image (R, R, 3) of a 3D mesh's side view, its mask, and the part per pixel.

    Background pixels take the colour of the nearest object pixel, so texture lookups at the outline
    never bleed the background in.
    """
    from scipy.ndimage import distance_transform_edt

    P = window.to_pixels(mesh.V, resolution)
    face, bary = rasterize(P, mesh.F, mesh.V[:, 2], resolution)
    mask = face >= 0
    colors = mesh.vertex_colors().astype(np.float64)
    img = np.zeros((resolution, resolution, 3))
    f = face[mask]
    corner = np.argmax(bary[mask], axis=1)  # the part of the pixel is that of its nearest corner
    img[mask] = colors[mesh.F[f, corner]]
    part = -np.ones((resolution, resolution), dtype=np.int64)
    if labels is not None:
        part[mask] = labels[mesh.F[f, corner]]
    _, (ii, jj) = distance_transform_edt(~mask, return_indices=True)
    return img[ii, jj].astype(np.float32), mask, part[ii, jj]


@dataclass
class PlanarView:
    """A 2D mesh made from a 3D mesh's side view.

    Attributes:
        mesh: the planar textured mesh, normalised to its own unit square (frame below).
        frame: maps the 3D mesh's (x, y) (normalised units) into the 2D mesh's frame.
        labels: (V,) part index per 2D vertex, or None when the 3D mesh had none.
    """

    mesh: Mesh
    frame: Normalization
    labels: np.ndarray | None

    def project(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) 3D points (the source's normalised units) -> their place in the 2D mesh's frame, z = 0."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3).copy()
        X[:, 2] = 0.0
        Y = self.frame.to_unit(X)
        Y[:, 2] = 0.0
        return Y


def planar_from_mesh(mesh: Mesh, labels: np.ndarray | None = None, config: PlanarConfig = PlanarConfig(),
                     frame: Normalization | None = None) -> PlanarView:
    """The side view of the 3D ``mesh`` as a 2D mesh in z = 0 with the view's colours as texture.

    ``frame`` defaults to the map that normalises the 2D mesh to its own unit square; give the source's
    frame to express a target shape in the source's units (never renormalise a target on its own).
    """
    R = config.texture_resolution
    if config.method == "silhouette":
        poly = silhouette_polygon(mesh.V, mesh.F)
        V2, F = triangulate_polygon(poly, config.n_vertices, config.min_hole_area)
        window = Window.around(V2, margin=0.02)
        texture, _, part = side_view_image(mesh, window, R, labels)
    elif config.method == "image":
        V2, F, window, texture, part = _via_image(mesh, labels, config)
    else:
        raise ValueError(f"PlanarConfig.method must be 'silhouette' or 'image', got {config.method!r}")
    V = np.column_stack([V2, np.zeros(len(V2))])
    if frame is None:
        lo, hi = V.min(axis=0), V.max(axis=0)
        frame = Normalization(center=0.5 * (lo + hi), scale=1.0 / float(np.max(hi - lo)))
    P = window.to_pixels(V2, R)
    ij = np.clip(np.floor(P).astype(np.int64), 0, R - 1)
    colors = texture[ij[:, 1], ij[:, 0]]
    TC = np.column_stack([P[:, 0] / R, 1.0 - P[:, 1] / R])  # OBJ: v = 0 at the image's bottom
    Vn = frame.to_unit(V)
    Vn[:, 2] = 0.0
    out = Mesh(V=Vn, F=F, TC=TC, FTC=F.copy(), texture=texture, colors=colors,
               name=f"{mesh.name}_2d", object_name=mesh.object_name)
    return PlanarView(mesh=out, frame=frame, labels=part[ij[:, 1], ij[:, 0]] if labels is not None else None)


def _via_image(mesh: Mesh, labels, config: PlanarConfig):
    """The side view rendered, then meshed by the image-to-mesh pipeline; vertices back in the 3D xy."""
    from apap_mi.mesh2d import Mesh2DConfig, mesh_from_mask

    R = config.texture_resolution
    window = Window.around(mesh.V, margin=0.05)
    texture, mask, part = side_view_image(mesh, window, R, labels)
    picture = np.where(mask[..., None], texture, 1.0).astype(np.float32)
    m2 = mesh_from_mask(picture, mask, Mesh2DConfig(n_vertices=config.n_vertices, keep_holes=True))
    # the pipeline's frame: pixel x = column coordinate, pixel y = R - row coordinate (y up)
    pix = m2.normalization.to_input(m2.V)[:, :2]
    V2 = window.to_plane(np.column_stack([pix[:, 0], R - pix[:, 1]]), R)
    return V2, m2.F, window, texture, part
