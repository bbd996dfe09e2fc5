"""Mesh input: formats, UVs and textures, cleaning, components, normalisation, errors."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from apap_mi.geometry import Mesh, MeshError, PoissonSystem, drop_small_components, load_mesh, save_obj
from apap_mi.geometry.mesh import Normalization, clean, normalize, unit_box
from conftest import grid_mesh


def _write_textured_obj(d, V, F, TC, FTC, tex):
    Image.fromarray((tex * 255).astype(np.uint8)).save(d / "tex.png")
    (d / "m.mtl").write_text("newmtl a\nmap_Kd tex.png\n")
    lines = ["mtllib m.mtl"] + [f"v {x} {y} {z}" for x, y, z in V] + [f"vt {u} {v}" for u, v in TC]
    lines += [f"f {a+1}/{ta+1} {b+1}/{tb+1} {c+1}/{tc+1}" for (a, b, c), (ta, tb, tc) in zip(F, FTC)]
    (d / "m.obj").write_text("\n".join(lines) + "\n")
    return d / "m.obj"


def test_obj_with_uv_seam_keeps_geometry_connected(tmp_path):
    # two triangles sharing an edge but with different UVs on each side (a seam)
    V = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    TC = np.array([[0, 0], [1, 0], [1, 1], [0.5, 0.5], [0.2, 0.9], [0, 1]])
    FTC = np.array([[0, 1, 2], [3, 4, 5]])
    tex = np.random.default_rng(0).uniform(size=(4, 4, 3)).astype(np.float32)
    m = load_mesh(_write_textured_obj(tmp_path, V, F, TC, FTC, tex))
    assert m.V.shape == (4, 3) and m.F.shape == (2, 3)
    assert m.has_texture and m.FTC.shape == (2, 3)
    np.testing.assert_allclose(m.texture, (tex * 255).astype(np.uint8) / 255.0, atol=1e-6)
    # normalised: largest extent 1, centred
    assert np.isclose(np.ptp(m.V, axis=0).max(), 1.0)
    np.testing.assert_allclose(0.5 * (m.V.min(0) + m.V.max(0)), 0, atol=1e-12)
    assert m.is_planar
    np.testing.assert_allclose(m.normalization.to_input(m.V), V, atol=1e-12)


def test_save_and_reload_round_trip_in_input_units(tmp_path):
    g = grid_mesh(3)
    g = g.with_vertices(g.V)
    p = save_obj(g, tmp_path / "out.obj")
    again = load_mesh(p, normalise=False)
    np.testing.assert_allclose(again.V, g.normalization.to_input(g.V), atol=1e-7)
    np.testing.assert_array_equal(again.F, g.F)
    assert again.has_texture


@pytest.mark.parametrize("ext", [".ply", ".off", ".glb"])
def test_other_formats(tmp_path, ext):
    tm = trimesh.creation.icosphere(1)
    if ext == ".ply":
        tm.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(tm.vertices), 1))
    path = tmp_path / f"s{ext}"
    tm.export(path)
    m = load_mesh(path)
    assert len(m.F) == len(tm.faces)
    assert len(m.V) == len(tm.vertices)
    if ext == ".ply":
        np.testing.assert_allclose(m.colors[0], [1, 0, 0])
    assert m.vertex_colors().shape == (len(m.V), 3)


def test_plain_mesh_gets_a_plain_colour():
    tm = trimesh.creation.box()
    m = clean(Mesh(tm.vertices, tm.faces))
    assert m.colors is None and not m.has_texture
    c = m.vertex_colors()
    assert c.shape == (len(m.V), 3) and np.all(c == c[0])


def test_cleaning_reports_repairs(tmp_path):
    # a quad as two triangles with the shared edge's vertices duplicated, a degenerate face,
    # a duplicate face and an unreferenced vertex
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [5, 5, 5.0]])
    F = np.array([[0, 1, 2], [3, 4, 5], [0, 1, 1], [2, 0, 1]])
    lines = [f"v {x} {y} {z}" for x, y, z in V] + [f"f {a+1} {b+1} {c+1}" for a, b, c in F]
    (tmp_path / "dup.obj").write_text("\n".join(lines))
    m = load_mesh(tmp_path / "dup.obj")
    assert len(m.V) == 4 and len(m.F) == 2
    text = " ".join(m.log)
    assert "merged 2 duplicate vertices" in text
    assert "degenerate" in text and "duplicate faces" in text and "unreferenced" in text
    # the file's indices still resolve: file vertex 3 and 2 are the same cleaned vertex
    assert m.source_index[3] == m.source_index[2]
    assert m.source_index[6] == -1
    # and the cleaned mesh is one component: one anchor suffices
    PoissonSystem(m.V, m.F, [0])


def test_unit_box_is_the_one_normalisation():
    """The box's centre goes to 0 and its largest side to 1; normalize() is that map, composed with the
    mesh's earlier one; the xy columns give a planar shape's unit square."""
    V = np.random.default_rng(0).uniform([-3, 1, 2], [5, 2, 2.5], (50, 3))
    box = unit_box(V)
    X = box.to_unit(V)
    np.testing.assert_allclose([X.min(0)[0], X.max(0)[0]], [-0.5, 0.5], atol=1e-15)  # x is the longest side
    np.testing.assert_allclose(0.5 * (X.min(0) + X.max(0)), 0, atol=1e-15)
    np.testing.assert_allclose(box.to_input(X), V, atol=1e-13)
    earlier = Normalization(center=np.array([1.0, -2.0, 0.5]), scale=4.0)
    m = normalize(Mesh(V, [[0, 1, 2]], normalization=earlier))
    np.testing.assert_array_equal(m.V, X)
    np.testing.assert_allclose(m.normalization.to_input(m.V), earlier.to_input(V), atol=1e-13)
    xy = unit_box(V[:, :2]).to_unit(V[:, :2])
    assert np.ptp(xy, axis=0).max() == pytest.approx(1.0)
    with pytest.raises(MeshError, match="mesh 'dot' has zero extent"):
        normalize(Mesh(np.ones((3, 3)), [[0, 1, 2]], name="dot"))


def test_floating_component_without_anchor_is_a_clear_error():
    a = trimesh.creation.icosphere(1)
    b = trimesh.creation.icosphere(0)
    b.vertices += [3, 0, 0]
    both = trimesh.util.concatenate([a, b])
    m = clean(Mesh(both.vertices, both.faces))
    with pytest.raises(MeshError, match=r"component 1 \(12 vertices"):
        PoissonSystem(m.V, m.F, [0])
    kept, old_to_new = drop_small_components(m, [0])
    assert len(kept.V) == len(a.vertices) and "floating" in kept.log[-1]
    assert np.all(old_to_new[len(a.vertices):] == -1)
    PoissonSystem(kept.V, kept.F, [0])


def test_missing_file_and_bad_format(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_mesh(tmp_path / "nope.obj")
    (tmp_path / "x.xyz").write_text("1 2 3")
    with pytest.raises(MeshError, match="unsupported format"):
        load_mesh(tmp_path / "x.xyz")


def test_object_name_from_metadata(tmp_path):
    g = grid_mesh(2)
    save_obj(g, tmp_path / "mesh.obj")
    (tmp_path / "metadata.json").write_text(json.dumps({"object_name": "cat"}))
    assert load_mesh(tmp_path / "mesh.obj").object_name == "cat"
