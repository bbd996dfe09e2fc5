"""Triangle meshes in memory: loading, cleaning, normalisation, components and OBJ output.

Conventions follow libigl: ``V`` (V, 3) positions, ``F`` (F, 3) vertex indices, ``TC`` (T, 2) texture
coordinates and ``FTC`` (F, 3) indices into ``TC``, so UV seams do not split the geometry (a split
would make the Poisson system see several disconnected pieces).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from apap_mi.errors import UserError, readable_file
from apap_mi.fileio import atomic_write_bytes

DEFAULT_COLOR = (0.72, 0.72, 0.75)
"""Plain colour given to meshes that have neither a texture nor vertex colours."""


class MeshError(UserError, ValueError):
    """A mesh that cannot be used as given; the message says why and what to do."""


@dataclass(frozen=True)
class Normalization:
    """Affine map between the input's units and the unit cube centred at the origin.

    ``V_normalised = (V_input - center) * scale``.
    """

    center: np.ndarray
    scale: float

    def to_unit(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=np.float64) - self.center) * self.scale

    def to_input(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) / self.scale + self.center

    @staticmethod
    def identity() -> "Normalization":
        return Normalization(center=np.zeros(3), scale=1.0)


@dataclass
class Mesh:
    """A triangle mesh, usually normalised to the unit cube.

    Attributes:
        V: (V, 3) float64 vertex positions.
        F: (F, 3) int64 triangle vertex indices.
        TC: (T, 2) float64 texture coordinates or None.
        FTC: (F, 3) int64 indices into ``TC`` or None.
        texture: (H, W, 3) float32 image in [0, 1] (display values, row 0 at the top) or None.
        colors: (V, 3) float32 vertex colours in [0, 1] or None.
        name: a short name (the file stem by default).
        normalization: maps these positions back to the input file's units.
        source_index: (V_input,) int64, for each vertex of the input file its index here (-1 if removed).
        object_name: what the mesh shows ("table"), used in prompts; from metadata when present.
        log: repairs made while loading, in words.
    """

    V: np.ndarray
    F: np.ndarray
    TC: np.ndarray | None = None
    FTC: np.ndarray | None = None
    texture: np.ndarray | None = None
    colors: np.ndarray | None = None
    name: str = "mesh"
    normalization: Normalization = field(default_factory=Normalization.identity)
    source_index: np.ndarray | None = None
    object_name: str | None = None
    log: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.V = np.ascontiguousarray(self.V, dtype=np.float64)
        self.F = np.ascontiguousarray(self.F, dtype=np.int64)
        if self.V.ndim != 2 or self.V.shape[1] != 3:
            raise MeshError(f"V must have shape (V, 3), got {self.V.shape}")
        if self.F.ndim != 2 or self.F.shape[1] != 3:
            raise MeshError(f"F must have shape (F, 3) (triangles), got {self.F.shape}")
        if len(self.F) == 0:
            raise MeshError("the mesh has no faces")
        if self.F.min() < 0 or self.F.max() >= len(self.V):
            raise MeshError(f"face indices must lie in [0, {len(self.V)}), got [{self.F.min()}, {self.F.max()}]")
        if not np.all(np.isfinite(self.V)):
            raise MeshError("vertex positions contain NaN or Inf")
        if (self.TC is None) != (self.FTC is None):
            raise MeshError("TC and FTC must be given together")
        if self.TC is not None:
            self.TC = np.ascontiguousarray(self.TC, dtype=np.float64)
            self.FTC = np.ascontiguousarray(self.FTC, dtype=np.int64)
            if self.FTC.shape != self.F.shape:
                raise MeshError(f"FTC must have the shape of F {self.F.shape}, got {self.FTC.shape}")
        if self.texture is not None:
            self.texture = np.ascontiguousarray(self.texture, dtype=np.float32)
            if self.texture.ndim == 2:
                self.texture = np.repeat(self.texture[..., None], 3, axis=-1)
            self.texture = self.texture[..., :3]
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, dtype=np.float32)[:, :3]
            if len(self.colors) != len(self.V):
                raise MeshError("colors must have one row per vertex")

    @property
    def is_planar(self) -> bool:
        """True for a 2D mesh: all vertices in the plane z = 0 (after normalisation)."""
        return bool(np.ptp(self.V[:, 2]) <= 1e-9 * max(1.0, np.ptp(self.V)) and abs(self.V[0, 2]) <= 1e-9)

    @property
    def has_texture(self) -> bool:
        return self.texture is not None and self.TC is not None

    def with_vertices(self, V: np.ndarray) -> "Mesh":
        """The same mesh (faces, UVs, texture, colours) with new positions."""
        return dataclasses.replace(self, V=np.asarray(V, dtype=np.float64), log=list(self.log))

    def vertex_colors(self) -> np.ndarray:
        """(V, 3) colours: the mesh's own, or the plain default colour."""
        if self.colors is not None:
            return self.colors
        return np.tile(np.asarray(DEFAULT_COLOR, dtype=np.float32), (len(self.V), 1))


# ----------------------------------------------------------------------------------------------
# Topology


def face_components(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) component label of each vertex, connectivity through shared vertices of faces."""
    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    A = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    _, labels = connected_components(A, directed=False)
    return labels


def boundary_vertices(F: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: vertices on an edge that only one face uses."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(E, axis=0, return_counts=True)
    out = np.zeros(n_vertices, dtype=bool)
    out[uniq[counts == 1].ravel()] = True
    return out


def double_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(F,) twice the area of each triangle."""
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    return np.linalg.norm(np.cross(e1, e2), axis=1)


# ----------------------------------------------------------------------------------------------
# Cleaning


def clean(mesh: Mesh, merge_tol: float = 1e-10) -> Mesh:
    """Merge duplicate vertices, drop degenerate/duplicate faces and unreferenced vertices.

    ``merge_tol`` is relative to the bounding-box diagonal. Every repair is appended to ``mesh.log``.
    ``source_index`` is composed so indices of the original file still resolve.
    """
    V, F, FTC, colors = mesh.V, mesh.F.copy(), mesh.FTC, mesh.colors
    log = list(mesh.log)
    src = mesh.source_index if mesh.source_index is not None else np.arange(len(V))
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) or 1.0

    src_map = np.arange(len(V))  # input vertex -> vertex after merging
    merged = _merge_duplicate_vertices(V, merge_tol * diag)
    if merged is not None:
        first, src_map = merged
        log.append(f"merged {len(V) - len(first)} duplicate vertices")
        V, F = V[first], src_map[F]
        colors = colors[first] if colors is not None else None

    keep, n_degenerate, n_duplicate = _valid_faces(V, F, diag)
    if n_degenerate:
        log.append(f"dropped {n_degenerate} degenerate faces")
    if n_duplicate:
        log.append(f"dropped {n_duplicate} duplicate faces")
    F = F[keep]
    FTC = FTC[keep] if FTC is not None else None
    if len(F) == 0:
        raise MeshError(f"mesh '{mesh.name}' has no valid faces after removing degenerate ones")

    used, remap = _referenced_vertices(len(V), F)
    if not used.all():
        log.append(f"dropped {int((~used).sum())} unreferenced vertices")
    V, F = V[used], remap[F]
    colors = colors[used] if colors is not None else None

    idx = remap[src_map]  # input-file vertex -> cleaned vertex
    source_index = np.where(src >= 0, idx[np.clip(src, 0, None)], -1)
    return dataclasses.replace(
        mesh, V=V, F=F, FTC=FTC, colors=colors, source_index=source_index, log=log
    )


def _merge_duplicate_vertices(V: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices at the same position, rounded to a grid of spacing ``tol`` (exact when ``tol`` <= 0).

    Returns ``(first, inverse)``: ``V[first]`` (K,) keeps one vertex per position and ``inverse`` (V,)
    is each vertex's index among them; None when every vertex is distinct.
    """
    q = np.round(V / tol).astype(np.int64) if tol > 0 else V
    _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
    if len(first) == len(V):
        return None
    return first, inverse.reshape(-1)


def _valid_faces(V: np.ndarray, F: np.ndarray, diag: float) -> tuple[np.ndarray, int, int]:
    """(F,) bool mask of the faces to keep, and how many were degenerate and how many duplicates.

    Degenerate: a repeated vertex index or an area below 1e-14 diag^2. Duplicate: the same vertex set as
    an earlier face, in any orientation (the first one is kept).
    """
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    zero_area = double_areas(V, F) <= 1e-14 * diag * diag
    valid = ~(repeated | zero_area)
    _, first_face = np.unique(np.sort(F, axis=1)[valid], axis=0, return_index=True)
    keep = np.zeros(len(F), dtype=bool)
    keep[np.flatnonzero(valid)[np.sort(first_face)]] = True
    return keep, int((~valid).sum()), int(valid.sum() - keep.sum())


def _referenced_vertices(n_vertices: int, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``used`` (V,) bool, the vertices some face refers to, and ``remap`` (V,) their new indices (-1 if unused)."""
    used = np.zeros(n_vertices, dtype=bool)
    used[F.ravel()] = True
    remap = -np.ones(n_vertices, dtype=np.int64)
    remap[used] = np.arange(int(used.sum()))
    return used, remap


def drop_small_components(mesh: Mesh, keep_ids: np.ndarray) -> tuple[Mesh, np.ndarray]:
    """Remove every component that contains none of the vertices ``keep_ids`` (e.g. the anchors).

    Returns the mesh and ``old_to_new`` (V,), the new index of each vertex (-1 where removed).
    """
    labels = face_components(mesh.F, len(mesh.V))
    keep_labels = np.unique(labels[np.asarray(keep_ids, dtype=np.int64)])
    keep_vertex = np.isin(labels, keep_labels)
    keep_face = keep_vertex[mesh.F[:, 0]]
    n_drop = int(len(np.unique(labels)) - len(keep_labels))
    old_to_new = -np.ones(len(mesh.V), dtype=np.int64)
    old_to_new[keep_vertex] = np.arange(int(keep_vertex.sum()))
    if n_drop == 0:
        return mesh, old_to_new
    log = list(mesh.log) + [
        f"dropped {n_drop} floating components without anchors ({int((~keep_face).sum())} faces, "
        f"{int((~keep_vertex).sum())} vertices)"
    ]
    src = mesh.source_index
    sub = dataclasses.replace(
        mesh,
        V=mesh.V[keep_vertex],
        F=old_to_new[mesh.F[keep_face]],
        FTC=mesh.FTC[keep_face] if mesh.FTC is not None else None,
        colors=mesh.colors[keep_vertex] if mesh.colors is not None else None,
        source_index=np.where(src >= 0, old_to_new[np.clip(src, 0, None)], -1) if src is not None else None,
        log=log,
    )
    return sub, old_to_new


# ----------------------------------------------------------------------------------------------
# Normalisation


def unit_box(V: np.ndarray, what: str = "the points") -> Normalization:
    """The map of the bounding box of ``V`` (N, k) into the unit cube centred at the origin.

    ``center`` is the box's centre and ``scale`` one over its largest side, so ``unit_box(V).to_unit(V)``
    spans [-0.5, 0.5] along that side. Give ``V[:, :2]`` for the unit square of a planar shape. This is
    the package's one definition of the unit-cube normalisation; :func:`normalize` composes it into
    ``mesh.normalization``. Raises :class:`MeshError`, naming ``what``, when all points coincide.
    """
    V = np.asarray(V, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    extent = float(np.max(hi - lo))
    if not extent > 0:
        raise MeshError(f"{what} has zero extent")
    return Normalization(center=0.5 * (lo + hi), scale=1.0 / extent)


def normalize(mesh: Mesh) -> Mesh:
    """Scale and translate into the unit cube centred at the origin (largest extent = 1, :func:`unit_box`).

    The composed transform back to the file's units is kept in ``normalization``.
    """
    box = unit_box(mesh.V, what=f"mesh '{mesh.name}'")
    prev = mesh.normalization
    # input -> prev unit -> new unit: (prev.to_unit(x) - center) * scale
    composed = Normalization(center=prev.to_input(box.center), scale=prev.scale * box.scale)
    V = box.to_unit(mesh.V)
    if np.ptp(mesh.V[:, 2]) <= 1e-12 * float(np.max(np.ptp(mesh.V, axis=0))):
        V[:, 2] = 0.0  # planar input: keep it exactly in z = 0
    return dataclasses.replace(mesh, V=V, normalization=composed, log=list(mesh.log))


# ----------------------------------------------------------------------------------------------
# Loading


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0


def _parse_mtl_texture(mtl_path: Path) -> Path | None:
    if not mtl_path.is_file():
        return None
    for line in mtl_path.read_text(errors="replace").splitlines():
        parts = line.strip().split()
        if parts and parts[0] == "map_Kd" and len(parts) > 1:
            tex = mtl_path.parent / parts[-1]
            return tex if tex.is_file() else None
    return None


def _read_obj(path: Path) -> dict:
    """Minimal OBJ reader that keeps the file's vertex order (APAP-Bench indices refer to it)."""
    V, TC, C, F, FTC = [], [], [], [], []
    mtllib = None
    has_ftc = True
    for raw in path.read_text(errors="replace").splitlines():
        parts = raw.split()
        if not parts:
            continue
        tag = parts[0]
        if tag == "v":
            V.append([float(x) for x in parts[1:4]])
            if len(parts) >= 7:
                C.append([float(x) for x in parts[4:7]])
        elif tag == "vt":
            TC.append([float(x) for x in parts[1:3]])
        elif tag == "f":
            corners = [p.split("/") for p in parts[1:]]
            vi = [int(c[0]) for c in corners]
            ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
            vi = [i - 1 if i > 0 else len(V) + i for i in vi]
            if any(t == 0 for t in ti):
                has_ftc = False
            ti = [t - 1 if t > 0 else len(TC) + t for t in ti]
            for k in range(1, len(vi) - 1):  # fan-triangulate polygons
                F.append([vi[0], vi[k], vi[k + 1]])
                FTC.append([ti[0], ti[k], ti[k + 1]])
        elif tag == "mtllib" and len(parts) > 1:
            mtllib = path.parent / " ".join(parts[1:])
    out = {"V": np.asarray(V, dtype=np.float64).reshape(-1, 3), "F": np.asarray(F, dtype=np.int64).reshape(-1, 3)}
    if TC and has_ftc:
        out["TC"] = np.asarray(TC, dtype=np.float64)
        out["FTC"] = np.asarray(FTC, dtype=np.int64)
        tex = _parse_mtl_texture(mtllib) if mtllib is not None else None
        if tex is None:  # official APAP-Bench keeps the texture beside the mesh
            for cand in ("texture.png", "texture.jpg", f"{path.stem}.png", "material_0.png"):
                if (path.parent / cand).is_file():
                    tex = path.parent / cand
                    break
        if tex is not None:
            out["texture"] = _read_image(tex)
    if C and len(C) == len(V):
        c = np.asarray(C, dtype=np.float32)
        out["colors"] = c / 255.0 if c.max() > 1.0 else c
    return out


def _read_trimesh(path: Path) -> dict:
    import trimesh

    loaded = trimesh.load(str(path), process=False, maintain_order=True)
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if hasattr(loaded, "dump") else []
        if not geoms:
            raise MeshError(f"{path}: the file holds no triangle mesh")
        loaded = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path}: the file holds no triangle mesh (got {type(loaded).__name__})")
    out = {"V": np.asarray(loaded.vertices, dtype=np.float64), "F": np.asarray(loaded.faces, dtype=np.int64)}
    visual = loaded.visual
    if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        uv = np.asarray(visual.uv, dtype=np.float64)
        image = getattr(getattr(visual, "material", None), "image", None)
        if image is None:
            image = getattr(getattr(visual, "material", None), "baseColorTexture", None)
        if len(uv) == len(out["V"]) and image is not None:
            out["TC"] = uv
            out["FTC"] = out["F"].copy()
            out["texture"] = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    elif getattr(visual, "kind", None) == "vertex":
        c = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        if len(c) == len(out["V"]):
            out["colors"] = c
    return out


SUPPORTED_FORMATS = (".obj", ".ply", ".off", ".glb", ".gltf", ".stl")


def load_mesh(path: str | os.PathLike, normalise: bool = True, object_name: str | None = None) -> Mesh:
    """Read OBJ/PLY/OFF/GLB into a cleaned (and by default normalised) :class:`Mesh`.

    UVs with their texture image, or vertex colours, are kept when present; a mesh with neither gets a
    plain colour. ``object_name`` defaults to ``metadata.json``'s ``object_name`` beside the file.
    """
    path = readable_file(path, "mesh file")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_FORMATS:
        raise MeshError(f"{path}: unsupported format '{ext}'; use one of {', '.join(SUPPORTED_FORMATS)}")
    try:
        data = _read_obj(path) if ext == ".obj" else _read_trimesh(path)
    except MeshError:
        raise
    except Exception as exc:  # a reader's own error on a damaged file: say which file, not where it broke
        raise MeshError(f"{path}: cannot read it as a {ext[1:].upper()} mesh ({type(exc).__name__}: {exc}); "
                        "is the file complete? re-export it from your modelling tool") from exc
    if len(data["F"]) == 0:
        raise MeshError(f"{path}: no faces found")
    if object_name is None:
        meta = path.parent / "metadata.json"
        if meta.is_file():
            import json

            try:
                object_name = json.loads(meta.read_text()).get("object_name")
            except (json.JSONDecodeError, AttributeError):
                object_name = None
    mesh = Mesh(**data, name=path.stem, object_name=object_name)
    mesh = clean(mesh)
    return normalize(mesh) if normalise else mesh


# ----------------------------------------------------------------------------------------------
# Writing


def save_obj(mesh: Mesh, path: str | os.PathLike, input_units: bool = True) -> Path:
    """Write ``mesh`` as OBJ (+ .mtl and texture PNG when textured), atomically.

    With ``input_units`` the positions are mapped back through ``mesh.normalization``.
    """
    path = Path(path)
    V = mesh.normalization.to_input(mesh.V) if input_units else mesh.V
    lines = [f"# apap_mi: {len(V)} vertices, {len(mesh.F)} faces"]
    if mesh.has_texture:
        from PIL import Image
        import io

        tex_name = f"{path.stem}_texture.png"
        buf = io.BytesIO()
        Image.fromarray((np.clip(mesh.texture, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
        atomic_write_bytes(path.parent / tex_name, buf.getvalue())
        mtl = f"newmtl material_0\nKd 1 1 1\nmap_Kd {tex_name}\n"
        atomic_write_bytes(path.with_suffix(".mtl"), mtl.encode())
        lines.append(f"mtllib {path.with_suffix('.mtl').name}")
    if mesh.colors is not None:
        lines += [f"v {x:.9g} {y:.9g} {z:.9g} {r:.6g} {g:.6g} {b:.6g}" for (x, y, z), (r, g, b) in zip(V, mesh.colors)]
    else:
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in V]
    if mesh.has_texture:
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.TC]
        lines.append("usemtl material_0")
        lines += [f"f {a+1}/{ta+1} {b+1}/{tb+1} {c+1}/{tc+1}" for (a, b, c), (ta, tb, tc) in zip(mesh.F, mesh.FTC)]
    else:
        lines += [f"f {a+1} {b+1} {c+1}" for a, b, c in mesh.F]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path
