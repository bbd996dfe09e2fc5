"""The mirror-symmetry term (apap_mi.geometry.symmetry, L_sym of the SecondStage): its planes, its loss, its effect."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from apap_mi.deform import DeformConfig, deform, symmetry_loss
from apap_mi.geometry.contact import UP_AXIS
from apap_mi.geometry.symmetry import mirror_planes
from conftest import grid_mesh, sample_lh_only, sphere_mesh


def test_a_symmetric_grid_has_its_x_plane_and_a_lopsided_one_none():
    m = grid_mesh(8)
    planes = mirror_planes(m.V, m.F, planar=True)
    assert [p.axis for p in planes] == [0] and planes[0].spread < 1e-9
    i = 40  # the centre vertex of the 9 x 9 grid maps to itself; a corner maps to the opposite corner
    assert planes[0].mirror[i] == i and planes[0].mirror[0] == 8
    V = m.V.copy()
    V[V[:, 0] > 0.2, 1] *= 1.5  # the right side stretched: not a mirror image of the left any more
    assert mirror_planes(V, m.F, planar=True) == []


def test_a_3d_shape_gets_each_plane_it_has():
    """An ellipsoid (axes 1, 0.8, 0.6) is mirror symmetric in x and z; with its upper right quarter raised it keeps z
    alone."""
    m = sphere_mesh(3)
    assert [p.axis for p in mirror_planes(m.V, m.F)] == [0, 2]
    V = m.V.copy()
    V[(V[:, 0] > 0) & (V[:, 1] > 0), 1] *= 1.4
    assert [p.axis for p in mirror_planes(V, m.F)] == [2]


def test_bad_inputs_are_refused():
    m = grid_mesh(4)
    with pytest.raises(ValueError, match="tolerance"):
        mirror_planes(m.V, m.F, tolerance=0)
    with pytest.raises(ValueError, match="need V"):
        mirror_planes(m.V[:, :2], m.F)


def test_the_loss_is_zero_for_mirrored_edits_and_measures_lopsided_ones():
    m = grid_mesh(8)
    V0 = torch.as_tensor(m.V)
    planes = [(p.axis, torch.as_tensor(p.mirror)) for p in mirror_planes(m.V, m.F, planar=True)]
    assert float(symmetry_loss(V0, V0, planes)) == 0.0
    wider = V0 * torch.tensor([1.3, 1.0, 1.0], dtype=V0.dtype) + torch.tensor([0.2, 0.1, 0.0], dtype=V0.dtype)
    assert float(symmetry_loss(wider, V0, planes)) == pytest.approx(0.0, abs=1e-24)  # widened and moved: still mirrored
    up = V0.clone()
    right = m.V[:, 0] > 1e-9
    up[right, 1] += 0.1  # the right half lifted by 0.1
    # each right vertex differs from its mirror by 0.1 in y, each left one likewise, the middle column not at all
    expected = 0.1 ** 2 * (1 - np.isclose(m.V[:, 0], 0).mean())
    assert float(symmetry_loss(up, V0, planes)) == pytest.approx(expected)


def test_the_demo_table_top_rises_level():
    """The shipped sample's right top corner is pulled up: with L_sym (and the ground contact, and no prior) the top's
    left half rises with its right half (at x = -0.3 within 0.01 of x = 0.3), where L_h alone leaves it 0.05 lower."""
    mesh, edit, alone = sample_lh_only()
    top = mesh.V[:, UP_AXIS] > mesh.V[:, UP_AXIS].max() - 1e-6
    left, right = (np.flatnonzero(top & (np.abs(mesh.V[:, 0] - x) < 0.03)) for x in (-0.3, 0.3))
    kept = deform(mesh, edit, DeformConfig(prior="exemplar", w_contact=1.0, w_symmetry=1.0, w_sds=0.0), progress=False)
    assert kept.mirror_planes == ("x",) and alone.mirror_planes == ()
    tilt = lambda r: r.mesh.V[right, UP_AXIS].mean() - r.mesh.V[left, UP_AXIS].mean()  # noqa: E731
    assert tilt(alone) > 0.03  # the negative control
    assert abs(tilt(kept)) < 0.01
    assert kept.handle_error_after < 0.01
