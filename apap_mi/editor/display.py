"""The mesh as the browser shows it: a binary glTF (GLB) with the texture or the vertex colours.

Unlit where the mesh has a texture or vertex colours (the look the prior sees with ``look='unlit'``),
lit where it has neither, so a plain mesh still shows its shape. A texture's UV seams split vertices
here (glTF has one index per corner), so :class:`MeshGLB` keeps the map from its vertices to the
mesh's and writes new positions (a live preview) without encoding the texture again.
"""

from __future__ import annotations

import io
import json
import struct

import numpy as np

from apap_mi.geometry.mesh import DEFAULT_COLOR, Mesh

_FLOAT, _UINT = 5126, 5125  # glTF componentType
_ARRAY, _ELEMENTS = 34962, 34963  # glTF bufferView target


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _pad4(data: bytes, fill: bytes = b"\0") -> bytes:
    return data + fill * (-len(data) % 4)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals: the sum of the adjacent faces' area-weighted normals (a lone vertex: +z)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], n)
    length = np.linalg.norm(N, axis=1, keepdims=True)
    return np.where(length > 0, N / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])


class MeshGLB:
    """GLB files of one mesh for any vertex positions: ``MeshGLB(mesh).glb(V)``.

    Attributes:
        corner_vertex: (K,) for each GLB vertex the mesh vertex it shows (identity without a texture).
    """

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self._extra: list[tuple[str, np.ndarray, str]] = []  # (attribute, data (K, n) float32, glTF type)
        if mesh.has_texture:
            pairs = np.stack([mesh.F.ravel(), mesh.FTC.ravel()], axis=1)
            unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
            self.corner_vertex = unique[:, 0]
            self.faces = inverse.reshape(-1, 3).astype(np.uint32)
            uv = mesh.TC[unique[:, 1]].astype(np.float32)
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image, the OBJ's up
            self._extra.append(("TEXCOORD_0", uv, "VEC2"))
            self._image = _png(mesh.texture)
        else:
            self.corner_vertex = np.arange(len(mesh.V))
            self.faces = mesh.F.astype(np.uint32)
            self._image = None
            if mesh.colors is not None:
                self._extra.append(("COLOR_0", mesh.colors.astype(np.float32), "VEC3"))
        self.unlit = mesh.has_texture or mesh.colors is not None

    def glb(self, V: np.ndarray | None = None) -> bytes:
        """The GLB of the mesh with positions ``V`` (N, 3) (default: the mesh's own)."""
        V = self.mesh.V if V is None else np.asarray(V, dtype=np.float64)
        P = np.ascontiguousarray(V[self.corner_vertex], dtype=np.float32)
        extra = list(self._extra)
        if not self.unlit:  # smooth shading of the deformed surface
            extra.append(("NORMAL", vertex_normals(V, self.mesh.F)[self.corner_vertex].astype(np.float32), "VEC3"))
        chunks: list[tuple[bytes, int | None]] = [(self.faces.tobytes(), _ELEMENTS), (P.tobytes(), _ARRAY)]
        chunks += [(np.ascontiguousarray(data).tobytes(), _ARRAY) for _, data, _ in extra]
        if self._image is not None:
            chunks.append((self._image, None))
        views, blob = [], b""
        for data, target in chunks:
            view = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
            if target is not None:
                view["target"] = target
            views.append(view)
            blob += _pad4(data)
        accessors = [
            {"bufferView": 0, "componentType": _UINT, "count": int(self.faces.size), "type": "SCALAR"},
            {"bufferView": 1, "componentType": _FLOAT, "count": len(P), "type": "VEC3",
             "min": P.min(axis=0).tolist(), "max": P.max(axis=0).tolist()},
        ]
        attributes = {"POSITION": 1}
        for k, (name, data, kind) in enumerate(extra):
            attributes[name] = len(accessors)
            accessors.append({"bufferView": 2 + k, "componentType": _FLOAT, "count": len(data), "type": kind})
        material: dict = {"doubleSided": True, "pbrMetallicRoughness": {
            "baseColorFactor": [1.0, 1.0, 1.0, 1.0] if self.unlit else [*DEFAULT_COLOR, 1.0],
            "metallicFactor": 0.0, "roughnessFactor": 0.9}}
        doc: dict = {
            "asset": {"version": "2.0", "generator": "apap_mi.editor"},
            "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": attributes, "indices": 0, "material": 0, "mode": 4}]}],
            "materials": [material], "accessors": accessors, "bufferViews": views,
            "buffers": [{"byteLength": len(blob)}],
        }
        if self.unlit:
            material["extensions"] = {"KHR_materials_unlit": {}}
            doc["extensionsUsed"] = ["KHR_materials_unlit"]
        if self._image is not None:
            material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
            doc["images"] = [{"bufferView": len(chunks) - 1, "mimeType": "image/png"}]
            doc["textures"] = [{"source": 0, "sampler": 0}]
            doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]  # clamp at the borders
        text = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
        body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
        return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body
