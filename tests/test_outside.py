"""Validation cases outside the APAP-Synth families (apap_mi.synth.outside).

The default suite builds two cheap cases (the marching-cubes scan and one picture through
``apap-mi mesh2d``); the full build of every case (about 30 s on two cores) is marked slow.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from apap_mi.edit import read_edit_json
from apap_mi.geometry.mesh import double_areas, face_components, load_mesh
from apap_mi.synth import outside
from apap_mi.synth.outside import DISPLACEMENT_RANGE, KINDS, OutsideCase


def _digest(case: OutsideCase) -> str:
    h = hashlib.sha256()
    for a in (case.mesh.V, case.mesh.F, case.edit.handle_ids, case.edit.handle_targets, case.edit.anchor_ids):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _check_case(case: OutsideCase) -> None:
    """Everything a case promises: one non-degenerate component, a well-posed small edit."""
    V, F, e = case.mesh.V, case.mesh.F, case.edit
    assert case.kind in KINDS
    assert 1000 <= len(V) <= 6000, f"{case.name}: {len(V)} vertices"
    assert face_components(F, len(V)).max() == 0, f"{case.name}: more than one connected component"
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    assert double_areas(V, F).min() > 1e-12 * diag**2, f"{case.name}: a degenerate triangle"
    assert len(np.unique(np.round(V / (1e-9 * diag)), axis=0)) == len(V), f"{case.name}: duplicate vertices"
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    assert used.all(), f"{case.name}: unreferenced vertices"
    e.validate(len(V))  # indices in range, handles unique, handles and anchors disjoint
    assert 1 <= len(e.handle_ids) <= 2 and 1 <= len(np.unique(e.anchor_ids)) <= 8
    assert np.array_equal(e.anchor_targets, V[e.anchor_ids]), "anchors stay where they are"
    lo, hi = DISPLACEMENT_RANGE
    frac = case.displacement_fractions()
    assert np.all((frac >= lo) & (frac <= hi)), f"{case.name}: |D_h| / diagonal = {frac}"
    # a handle lies well outside every anchor's region (radius r), so the edit is not pinned in place
    gap = np.linalg.norm(V[e.handle_ids][:, None] - V[e.anchor_ids][None], axis=-1).min()
    assert gap > max(0.05 * diag, 4 * e.region_radius), f"{case.name}: a handle lies {gap / diag:.2f} diagonals from an anchor"
    if case.kind == "image":
        assert case.mesh.is_planar and case.dim == "2d" and case.mesh.has_texture and case.image is not None
        assert np.allclose(e.handle_targets[:, 2], 0.0)
    else:
        assert not case.mesh.is_planar and case.dim == "3d"
        # a closed, consistently oriented 2-manifold: every directed edge once, its reverse once
        E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        key = E[:, 0] * len(V) + E[:, 1]
        assert len(np.unique(key)) == len(key) and np.isin(E[:, 1] * len(V) + E[:, 0], key).all(), case.name
        signed_volume = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0
        assert signed_volume > 0, f"{case.name}: the triangles face inward"


@pytest.fixture(scope="module")
def cheap_cases() -> list[OutsideCase]:
    return outside.scan_cases() + outside.fish_image_cases()


def test_swing_moves_the_first_point_by_the_chord_and_keeps_distances():
    rng = np.random.default_rng(0)
    X, pivot, axis = rng.normal(size=(4, 3)), rng.normal(size=3), rng.normal(size=3)
    Y = outside.swing(X, pivot, axis, 0.3)
    assert np.linalg.norm(Y[0] - X[0]) == pytest.approx(0.3)
    assert np.allclose(np.linalg.norm(Y - pivot, axis=1), np.linalg.norm(X - pivot, axis=1))
    assert np.allclose(np.linalg.norm(Y[:, None] - Y[None], axis=-1), np.linalg.norm(X[:, None] - X[None], axis=-1))
    with pytest.raises(ValueError, match="cannot move"):
        outside.swing(X, pivot, axis, 1e3)


def test_cheap_cases_pass_the_checks(cheap_cases):
    assert [c.kind for c in cheap_cases] == ["scan", "image"]
    assert cheap_cases[0].mesh.colors is None and not cheap_cases[0].mesh.has_texture  # a scan has no colours
    for case in cheap_cases:
        _check_case(case)


def test_cases_build_deterministically(cheap_cases):
    again = outside.scan_cases() + outside.fish_image_cases()
    assert [_digest(c) for c in again] == [_digest(c) for c in cheap_cases]


def test_written_case_loads_back(cheap_cases, tmp_path):
    for case in cheap_cases:
        entry = outside.write_case(case, tmp_path)
        mesh = load_mesh(tmp_path / entry["mesh"])  # as `apap-mi deform` loads it: cleaned and normalised
        edit = read_edit_json(tmp_path / entry["edit"], mesh)
        assert len(mesh.V) == len(case.mesh.V) and np.array_equal(mesh.F, case.mesh.F)
        assert np.array_equal(edit.handle_ids, case.edit.handle_ids)
        assert np.array_equal(np.sort(edit.anchor_ids), np.sort(case.edit.anchor_ids))
        assert np.allclose(mesh.normalization.to_input(edit.handle_targets), case.edit.handle_targets, atol=1e-9)
        assert mesh.object_name == case.mesh.object_name  # from metadata.json beside the mesh
        assert mesh.is_planar == (case.dim == "2d") and mesh.has_texture == case.mesh.has_texture
        if case.image is not None:
            assert (tmp_path / case.name / "picture.png").is_file()


def test_outside_cases_rejects_an_unknown_dim():
    with pytest.raises(ValueError, match="dim must be"):
        outside.outside_cases("4d")


@pytest.mark.slow
def test_every_case(tmp_path):
    cases = outside.outside_cases("both")
    names = [c.name for c in cases]
    assert len(set(names)) == len(names)
    assert sum(c.dim == "3d" for c in cases) >= 6 and sum(c.dim == "2d" for c in cases) >= 10
    assert sum(c.dim == "3d" and c.mesh.colors is None for c in cases) >= 2
    assert {"animal", "figure", "tool", "scan", "image"} <= {c.kind for c in cases}
    for case in cases:
        _check_case(case)
    index = outside.write_cases(tmp_path, "3d")
    assert (tmp_path / "cases.json").is_file() and len(index) == sum(c.dim == "3d" for c in cases)
    for entry in index:
        mesh = load_mesh(tmp_path / entry["mesh"])
        read_edit_json(tmp_path / entry["edit"], mesh)
        assert (mesh.colors is not None) == (entry["colors"] == "vertex")


@pytest.mark.slow
def test_pictures_are_meshed_exactly_as_the_command_line_does(tmp_path):
    """mesh_picture runs the CLI's entry point in-process; a real `apap-mi mesh2d` gives the same file."""
    from PIL import Image

    case = outside.cat_image_cases()[0]
    Image.fromarray(case.image).save(tmp_path / "picture.png")
    exe = Path(sys.executable).with_name("apap-mi")
    cmd = [str(exe) if exe.is_file() else shutil.which("apap-mi"), "mesh2d", str(tmp_path / "picture.png"),
           "--out", str(tmp_path / "cli"), "--vertices", str(outside.N_VERTICES_2D), "--object", "cat"]
    subprocess.run(cmd, check=True, capture_output=True)
    mesh = load_mesh(tmp_path / "cli" / "mesh.obj", normalise=False)
    assert np.array_equal(mesh.F, case.mesh.F) and np.allclose(mesh.V, case.mesh.V, atol=0)
