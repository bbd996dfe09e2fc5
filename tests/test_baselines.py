"""The ARAP baseline fixes the rotation an edit leaves free, and no exploded result is reported complete."""

import json

import numpy as np
import pytest

from apap_mi import baselines
from apap_mi.baselines import arap, run_arap_to_folder
from apap_mi.checks import DeformedMeshError, check_deformed
from apap_mi.edit import Edit
from apap_mi.errors import UserError
from apap_mi.geometry import Mesh
from conftest import grid_mesh, sphere_mesh

OUTPUTS = ("report.json", "deformed.obj", "summary.png")


def _edit(m, handles, anchors, d, r=0.0):
    return Edit(handles, m.V[handles] + d, anchors, m.V[anchors], region_radius=r)


def _poles(m):
    return int(np.argmax(m.V[:, 1])), int(np.argmin(m.V[:, 1]))


def bumped_grid(n: int = 8) -> Mesh:
    """A 3D height field over a square, flat (z = 0) along its border, so border rows are collinear."""
    g = grid_mesh(n)
    V = g.V.copy()
    x, y = V[:, 0] - V[:, 0].min(), V[:, 1] - V[:, 1].min()
    V[:, 2] = 0.3 * np.sin(np.pi * x / np.ptp(x)) * np.sin(np.pi * y / np.ptp(y))
    return Mesh(V, g.F, name="bump")


def _edge_lengths(V, F):
    return np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=-1)


def _rotate_about(V, p, a, angle):
    """V turned by ``angle`` about the line through p along a (Rodrigues, independent of the library's)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(angle * a / np.linalg.norm(a)).as_matrix()
    return (V - p) @ R.T + p


def test_two_point_3d_edit_is_turned_to_the_source_orientation(tmp_path):
    """One handle, one anchor in 3D: ARAP is free to turn about their line; the result is the closest turn."""
    m = sphere_mesh(2)
    h, a = _poles(m)
    e = _edit(m, [h], [a], [0.1, 0.15, 0.05], r=1e-4)  # r below the edge length: regions stay single vertices
    assert len(e.with_regions(m.V, handles=False).anchor_ids) == 1
    out = arap(m, e).V
    check_deformed(m.V, out, what="ARAP")
    np.testing.assert_allclose(out[[h, a]], np.concatenate([e.handle_targets, e.anchor_targets]), atol=1e-9)
    # measured: any further turn about the constraint line moves the mesh away from the source ...
    p, axis = e.anchor_targets[0], e.handle_targets[0] - e.anchor_targets[0]
    dist = lambda V: np.sum((V - m.V) ** 2)  # noqa: E731
    for angle in (-0.2, -0.02, 0.02, 0.2):
        assert dist(_rotate_about(out, p, axis, angle)) > dist(out)
    # ... and from any member of the family the fix returns to the same one, changing no edge length
    b = np.array([h, a])
    bc = np.concatenate([e.handle_targets, e.anchor_targets])
    V_turned, turned = baselines.fix_free_rotations(m.V, m.F, _rotate_about(out, p, axis, 1.3), b, bc, 3)
    assert turned == [0]
    np.testing.assert_allclose(V_turned, out, atol=1e-9)
    np.testing.assert_allclose(_edge_lengths(V_turned, m.F), _edge_lengths(out, m.F), atol=1e-9)
    _, report = run_arap_to_folder(m, e, tmp_path / "out", resolution=32)
    assert report["status"] == "complete" and report["handle_error_after"] < 1e-9


def test_well_constrained_3d_edit_is_left_as_igl_returns_it(tmp_path):
    m = sphere_mesh(2)
    h, a = _poles(m)
    e = _edit(m, [h], [a], [0.1, 0.15, 0.05], r=0.2)  # the anchor region gathers 9 vertices
    used = e.with_regions(m.V, handles=False)
    out = arap(m, used)
    b = np.concatenate([used.handle_ids, used.anchor_ids])
    bc = np.concatenate([used.handle_targets, used.anchor_targets])
    V, turned = baselines.fix_free_rotations(m.V, m.F, out.V, b, bc, 3)
    assert turned == [] and np.array_equal(V, out.V)  # negative control: nothing to fix, nothing changed
    check_deformed(m.V, out.V, what="ARAP")
    np.testing.assert_allclose(out.V[h], e.handle_targets[0], atol=1e-9)
    _, report = run_arap_to_folder(m, e, tmp_path / "out", resolution=32)
    assert report["status"] == "complete" and report["handle_error_after"] < 1e-9
    assert json.loads((tmp_path / "out" / "report.json").read_text())["status"] == "complete"
    assert (tmp_path / "out" / "deformed.obj").is_file()


def test_collinear_3d_constraints_are_turned_and_a_fourth_needs_no_turn():
    m = bumped_grid(8)
    assert not m.is_planar
    row = [0, 4, 8]  # the bottom border, z = 0: on one line, also after a move along it
    e = _edit(m, row[:1], row[1:], [0.05, 0.0, 0.0])
    b, bc = np.array(row), np.concatenate([e.handle_targets, e.anchor_targets])
    out = arap(m, e).V
    np.testing.assert_allclose(out[row], bc, atol=1e-9)
    _, turned = baselines.fix_free_rotations(m.V, m.F, out, b, bc, 3)
    assert turned == [0]
    p, axis = bc[0], bc[2] - bc[1]
    assert all(np.sum((_rotate_about(out, p, axis, t) - m.V) ** 2) > np.sum((out - m.V) ** 2) for t in (-0.1, 0.1))
    fixed = _edit(m, row[:1], row[1:] + [80], [0.05, 0.0, 0.0])  # the opposite corner leaves the line
    b4 = np.array(row + [80])
    bc4 = np.concatenate([fixed.handle_targets, fixed.anchor_targets])
    assert baselines.fix_free_rotations(m.V, m.F, arap(m, fixed).V, b4, bc4, 3)[1] == []


def test_2d_edits_turn_only_about_a_single_point():
    m = grid_mesh(8, jitter=0.2)
    e = _edit(m, [80], [0], [0.1, 0.1, 0.0])
    out = arap(m, e)
    check_deformed(m.V, out.V, what="ARAP")
    assert np.all(out.V[:, 2] == 0)
    b, bc = np.array([80, 0]), np.concatenate([e.handle_targets, e.anchor_targets])
    assert baselines.fix_free_rotations(m.V, m.F, out.V, b, bc, 2)[1] == []  # two distinct points fix 2D
    # two vertices whose targets coincide pin one point only: the mesh may turn about it; the source wins
    spun = m.V.copy()
    c, s = np.cos(0.7), np.sin(0.7)
    spun[:, :2] = (m.V[:, :2] - m.V[0, :2]) @ np.array([[c, -s], [s, c]]).T + m.V[0, :2]
    V, turned = baselines.fix_free_rotations(m.V, m.F, spun, np.array([80, 0]), m.V[[0, 0]], 2)
    assert turned == [0]
    np.testing.assert_allclose(V, m.V, atol=1e-9)


def test_check_deformed_detects_non_finite_and_exploded_meshes():
    m = sphere_mesh(2)
    rng = np.random.default_rng(0)
    mild = m.V * [1.2, 0.9, 1.0] + rng.normal(scale=0.02, size=m.V.shape)
    check_deformed(m.V, mild)  # negative control: an ordinary deformation passes
    check_deformed(m.V, m.V * 9.0)  # just inside the 10x bound
    with pytest.raises(DeformedMeshError, match="100x the source's"):
        check_deformed(m.V, m.V * 100.0, what="ARAP")
    with pytest.raises(DeformedMeshError, match="0.01x the source's"):
        check_deformed(m.V, m.V * 0.01)
    V = m.V.copy()
    V[7, 1] = np.nan
    with pytest.raises(DeformedMeshError, match=r"ARAP produced 1 vertices with NaN/Inf.*vertex 7"):
        check_deformed(m.V, V, what="ARAP")
    assert issubclass(DeformedMeshError, UserError) and issubclass(DeformedMeshError, ValueError)


def test_exploded_arap_result_is_not_written(tmp_path, monkeypatch):
    """Whatever igl returns, run_arap_to_folder writes a 'complete' report only for a sane mesh."""
    m = sphere_mesh(2)
    h, a = _poles(m)
    e = _edit(m, [h], [a], [0.0, 0.1, 0.0], r=0.2)
    monkeypatch.setattr(baselines, "arap", lambda mesh, edit, max_iter: mesh.with_vertices(mesh.V * 50.0))
    with pytest.raises(DeformedMeshError, match="ARAP produced a mesh whose bounding-box diagonal"):
        run_arap_to_folder(m, e, tmp_path / "out", resolution=32)
    assert not any((tmp_path / "out" / f).exists() for f in OUTPUTS)
