"""Edit instructions: official keypoint files, position-based JSON, validation, regions."""

import dataclasses
import json

import numpy as np
import pytest

from apap_mi.edit import (Edit, EditError, edit_from_dict, read_edit_json, read_keypoints, rotation_matrix, write_edit_json,
                          write_keypoints)
from apap_mi.geometry import Mesh, load_mesh, save_obj
from conftest import grid_mesh, sphere_mesh


def test_keypoint_files_round_trip(tmp_path):
    g = grid_mesh(4)
    save_obj(g, tmp_path / "mesh.obj")
    m = load_mesh(tmp_path / "mesh.obj")
    e = Edit([3], m.V[[3]] + [0, 0.1, 0], [10], m.V[[10]])
    write_keypoints(e, m, tmp_path / "kp")
    e2 = read_keypoints(tmp_path / "kp/user_single_keypoints.txt", tmp_path / "kp/constraint_single_keypoints.txt", m)
    np.testing.assert_array_equal(e2.handle_ids, [3])
    np.testing.assert_allclose(e2.handle_targets, e.handle_targets, atol=1e-8)
    np.testing.assert_allclose(e2.anchor_targets, m.V[[10]], atol=1e-8)


def test_json_snaps_to_nearest_vertex_in_file_units(tmp_path):
    m = sphere_mesh(2)
    i, j = 7, 30
    to_in = m.normalization.to_input
    data = {"handles": [{"position": (to_in(m.V[i]) + 1e-4).tolist(), "target": to_in(m.V[i] + [0, 0.2, 0]).tolist()}],
            "anchors": [{"position": to_in(m.V[j]).tolist()}], "region_radius": 0.02}
    (tmp_path / "e.json").write_text(json.dumps(data))
    e = read_edit_json(tmp_path / "e.json", m)
    assert e.handle_ids.tolist() == [i] and e.anchor_ids.tolist() == [j]
    np.testing.assert_allclose(e.handle_targets[0], m.V[i] + [0, 0.2, 0], atol=1e-9)
    assert e.region_radius == 0.02
    write_edit_json(e, m, tmp_path / "again.json")
    e2 = read_edit_json(tmp_path / "again.json", m)
    np.testing.assert_allclose(e2.handle_targets, e.handle_targets)


@pytest.mark.parametrize(
    "edit, message",
    [
        (Edit([0], [[0, 0, 0]], [], np.zeros((0, 3))), "no anchors"),
        (Edit([999], [[0, 0, 0]], [1], [[0, 0, 0]]), "out of range"),
        (Edit([2], [[0, np.nan, 0]], [1], [[0, 0, 0]]), "not finite"),
        (Edit([2], [[0, 0, 0]], [2], [[0, 0, 0]]), "both a handle and an anchor"),
        (Edit([], np.zeros((0, 3)), [1], [[0, 0, 0]]), "no handles"),
    ],
)
def test_validation_messages(edit, message):
    with pytest.raises(EditError, match=message):
        edit.validate(50)


def test_bad_json(tmp_path):
    m = grid_mesh(2)
    with pytest.raises(EditError, match="three numbers"):
        edit_from_dict({"handles": [{"position": [0, 0], "target": [0, 0, 0]}], "anchors": []}, m)
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(EditError, match="not valid JSON"):
        read_edit_json(tmp_path / "bad.json", m)
    with pytest.raises(FileNotFoundError):
        read_edit_json(tmp_path / "missing.json", m)


def test_out_of_range_keypoint_index(tmp_path):
    m = grid_mesh(2)
    (tmp_path / "h.txt").write_text("100 0 0 0\n")
    (tmp_path / "a.txt").write_text("0 0 0 0\n")
    with pytest.raises(EditError, match="out of range"):
        read_keypoints(tmp_path / "h.txt", tmp_path / "a.txt", m)


def test_regions_gather_radius_and_keep_displacement():
    m = grid_mesh(10)
    V = m.V
    h, a = 60, 5
    e = Edit([h], V[[h]] + [0.1, 0, 0], [a], V[[a]], region_radius=0.12)
    r = e.with_regions(V, handles=True, anchors=True)
    within_h = set(np.flatnonzero(np.linalg.norm(V - V[h], axis=1) <= 0.12).tolist())
    within_a = set(np.flatnonzero(np.linalg.norm(V - V[a], axis=1) <= 0.12).tolist())
    assert set(r.anchor_ids.tolist()) == within_a
    assert set(r.handle_ids.tolist()) == within_h - within_a
    np.testing.assert_allclose(r.handle_targets - V[r.handle_ids], 0.1 * np.eye(3)[[0] * len(r.handle_ids)])
    np.testing.assert_allclose(r.anchor_targets, V[r.anchor_ids])
    r.validate(len(V))


def test_keypoint_files_are_never_grown_twice(tmp_path):
    """Single listed vertices are seeds (grown as an edit JSON's); files that already list a region (two
    vertices within 2r) are used as listed, so growing them again adds nothing."""
    from apap_mi.config import DeformConfig, prepare_edit

    g = grid_mesh(41)  # spacing 0.025 in normalised units
    save_obj(g, tmp_path / "mesh.obj")
    m = load_mesh(tmp_path / "mesh.obj")
    h, a = 41 * 35 + 20, 41 * 3 + 20
    seeds = Edit([h], m.V[[h]] + [0, 0.1, 0], [a], m.V[[a]], region_radius=0.03)
    write_keypoints(seeds, m, tmp_path / "seeds")
    regions = seeds.with_regions(m.V, handles=True, anchors=True)  # what an annotator's region files list
    assert len(regions.handle_ids) > 1 and len(regions.anchor_ids) > 1
    write_keypoints(regions, m, tmp_path / "regions")

    def read(folder, r=0.03):
        return read_keypoints(tmp_path / folder / "user_single_keypoints.txt",
                              tmp_path / folder / "constraint_single_keypoints.txt", m, region_radius=r)

    def used(edit):
        return prepare_edit(m, edit, DeformConfig(prior="none", region_handles=True).resolved(m, edit))

    assert read("seeds").region_radius == 0.03
    grown = used(read("seeds"))
    np.testing.assert_array_equal(np.sort(grown.handle_ids), np.sort(regions.handle_ids))
    listed = read("regions")
    assert listed.region_radius == 0.0
    for name in ("handle_ids", "anchor_ids"):
        np.testing.assert_array_equal(getattr(used(listed), name), getattr(regions, name))
    # negative control: the same region files grown with r again reach further (what "twice" would do)
    twice = dataclasses.replace(listed, region_radius=0.03).with_regions(m.V, handles=True, anchors=True)
    assert len(twice.handle_ids) > len(regions.handle_ids) and len(twice.anchor_ids) > len(regions.anchor_ids)
    # two separate handles farther apart than 2r are still seeds
    far = Edit([h, h + 8], m.V[[h, h + 8]] + [0, 0.1, 0], [a], m.V[[a]], region_radius=0.03)
    write_keypoints(far, m, tmp_path / "far")
    assert read("far").region_radius == 0.03

# ----------------------------------------------------------------------------------------------
# Handle rotations (complex 3D deformations)


def _scaled_sphere(tmp_path):
    """The ellipsoid written in other units (x 3, shifted), loaded back: a non-trivial normalisation."""
    m = sphere_mesh(2)
    save_obj(m.with_vertices(m.V * 3.0 + [1.0, 2.0, -1.0]), tmp_path / "big.obj", input_units=False)
    return load_mesh(tmp_path / "big.obj")


def test_rotation_fields_are_read_in_file_units_and_written_back(tmp_path):
    m = _scaled_sphere(tmp_path)
    to_in, scale = m.normalization.to_input, m.normalization.scale
    i, j, a = 7, 30, 60
    data = {"handles": [{"position": to_in(m.V[i]).tolist(), "target": to_in(m.V[i] + 0.1).tolist(),
                         "rotation": [0.0, 0.0, -1.5708], "pivot": to_in(m.V[j]).tolist(), "radius": 0.9}],
            "anchors": [{"position": to_in(m.V[a]).tolist()}]}
    e = edit_from_dict(data, m)
    assert scale != pytest.approx(1.0)
    np.testing.assert_allclose(e.handle_rotations, [[0.0, 0.0, -1.5708]])  # unit-free
    np.testing.assert_allclose(e.handle_pivots, m.V[[j]], atol=1e-9)  # normalised like positions
    np.testing.assert_allclose(e.handle_radii, [0.9 * scale])  # a length: scaled, not shifted
    back = e.to_json(m)["handles"][0]
    np.testing.assert_allclose(back["pivot"], data["handles"][0]["pivot"], atol=1e-9)
    assert back["radius"] == pytest.approx(0.9) and back["rotation"] == [0.0, 0.0, -1.5708]
    # the same edit given on the mesh in normalised units is the same Edit
    unit = Mesh(m.V, m.F)
    same = edit_from_dict({"handles": [{"position": m.V[i].tolist(), "target": (m.V[i] + 0.1).tolist(),
                                        "rotation": [0, 0, -1.5708], "pivot": m.V[j].tolist(), "radius": 0.9 * scale}],
                           "anchors": [{"position": m.V[a].tolist()}]}, unit)
    np.testing.assert_allclose(same.handle_pivots, e.handle_pivots, atol=1e-9)
    np.testing.assert_allclose(same.handle_radii, e.handle_radii)


def test_edits_without_rotations_load_and_write_as_before():
    m = Mesh(sphere_mesh(2).V, sphere_mesh(2).F)  # file units = normalised units: the JSON comes back as given
    data = {"handles": [{"position": m.V[7].tolist(), "target": (m.V[7] + 0.1).tolist()}],
            "anchors": [{"position": m.V[30].tolist()}], "region_radius": 0.01}
    e = edit_from_dict(data, m)
    assert not e.has_rotations and not e.rotating.any() and np.all(e.handle_radii == 0)
    assert e.to_json(m) == data  # no new keys


def test_a_rotating_handle_without_target_goes_where_the_pivot_turns_it():
    m = Mesh(sphere_mesh(2).V, sphere_mesh(2).F)
    i, j = 7, 30
    omega = [0.0, 0.6, 0.0]
    e = edit_from_dict({"handles": [{"position": m.V[i].tolist(), "rotation": omega, "pivot": m.V[j].tolist(),
                                     "radius": 0.3}], "anchors": [{"position": m.V[60].tolist()}]}, m)
    np.testing.assert_allclose(e.handle_targets[0], m.V[j] + rotation_matrix(omega) @ (m.V[i] - m.V[j]), atol=1e-12)
    assert np.isnan(edit_from_dict({"handles": [{"position": m.V[i].tolist(), "rotation": omega, "radius": 0.3}],
                                    "anchors": [{"position": m.V[60].tolist()}]}, m).handle_pivots).all()


@pytest.mark.parametrize("handle, message", [
    ({"rotation": [0, 0, 0, 1], "radius": 0.2}, "three numbers .axis-angle"),
    ({"rotation": [0, 0, "a"], "radius": 0.2}, "three numbers"),
    ({"rotation": [0, 0, 90], "radius": 0.2}, "radians"),
    ({"rotation": [0, 0, 1]}, "needs a 'radius'"),
    ({"rotation": [0, 0, 1], "radius": 0}, "'radius' must be a number > 0"),
    ({"rotation": [0, 0, 1], "radius": -1}, "'radius' must be a number > 0"),
    ({"rotation": [0, 0, 1], "radius": "big"}, "'radius' must be a number > 0"),
    ({"rotation": [0, 0, 1], "radius": 0.2, "pivot": [9, 0, 0]}, "outside the mesh's bounding box"),
    ({"rotation": [0, 0, 1], "radius": 0.2, "pivot": [0, 0]}, "'pivot' must be a list of three"),
    ({"radius": 0.2}, "'radius' without 'rotation'"),
    ({"pivot": [0, 0, 0]}, "'pivot' without 'rotation'"),
])
def test_bad_rotation_fields_are_named(handle, message):
    m = sphere_mesh(2)
    data = {"handles": [{"position": m.V[7].tolist(), "target": m.V[7].tolist(), **handle}],
            "anchors": [{"position": m.V[30].tolist()}]}
    with pytest.raises(EditError, match=message):
        edit_from_dict(data, m, where="e.json")


def test_a_2d_rotation_turns_about_z_only():
    m = grid_mesh(4)
    handle = {"position": m.V[24].tolist(), "target": m.V[24].tolist(), "radius": 0.2}
    with pytest.raises(EditError, match=r"2D .* about z only"):
        edit_from_dict({"handles": [{**handle, "rotation": [0.1, 0, 1]}], "anchors": [{"position": m.V[0].tolist()}]}, m)
    e = edit_from_dict({"handles": [{**handle, "rotation": [0, 0, 1]}], "anchors": [{"position": m.V[0].tolist()}]}, m)
    assert e.rotating.tolist() == [True]
    with pytest.raises(EditError, match="about z only"):
        Edit([24], m.V[[24]], [0], m.V[[0]], handle_rotations=[[1.0, 0, 0]], handle_radii=[0.2]).validate(len(m.V), m.V)


@pytest.mark.parametrize("fields, message", [
    (dict(handle_rotations=[[0, 0, 1.0]]), "needs a radius > 0"),
    (dict(handle_radii=[0.3]), "radius without a rotation"),
    (dict(handle_rotations=[[0, 0, np.inf]], handle_radii=[0.3]), "not finite"),
    (dict(handle_rotations=[[0, 0, 7.0]], handle_radii=[0.3]), "exceeds 2π"),
    (dict(handle_rotations=[[0, 0, 1.0]], handle_radii=[0.3], handle_pivots=[[0, 5, 0]]), "outside"),
    (dict(handle_rotations=[[0, 0, 1.0], [0, 0, 1.0]], handle_radii=[0.3]), "one row per handle"),
])
def test_api_rotation_fields_are_validated(fields, message):
    m = sphere_mesh(2)
    with pytest.raises(EditError, match=message):
        Edit([7], m.V[[7]], [30], m.V[[30]], **fields).validate(len(m.V), m.V)


def test_regions_around_a_rotating_handle_follow_its_rigid_motion():
    m = grid_mesh(10)
    V = m.V
    h, a = 60, 5
    omega = np.array([0.0, 0.0, 0.4])
    e = Edit([h], V[[h]] + [0.1, 0, 0], [a], V[[a]], region_radius=0.12, handle_rotations=[omega], handle_radii=[0.3])
    r = e.with_regions(V, handles=True, anchors=True)
    R = rotation_matrix(omega)
    np.testing.assert_allclose(r.handle_targets, e.handle_targets[0] + (V[r.handle_ids] - V[h]) @ R.T, atol=1e-12)
    assert r.rotating.tolist() == [True] + [False] * (len(r.handle_ids) - 1)  # only the seed carries it
    r.validate(len(V), V)
