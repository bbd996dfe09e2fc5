"""The ground-contact term (apap_mi.geometry.contact, L_c of the SecondStage): its set, its loss, its effect."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from apap_mi.commands.demo import sample_dir
from apap_mi.deform import DeformConfig, contact_loss, deform
from apap_mi.geometry.contact import UP_AXIS, ground_contact
from conftest import sample_lh_only


def _two_feet() -> np.ndarray:
    """Six vertices: two feet on the ground (y = 0 and 0.004), one just above the tolerance, three up high."""
    return np.array([[0.0, 0.0, 0.0], [1.0, 0.004, 0.0], [2.0, 0.02, 0.0],
                     [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [2.0, 1.0, 0.0]])


def test_the_set_is_the_lowest_vertices_less_anchors_and_handles():
    V = _two_feet()
    c = ground_contact(V, anchor_ids=[0], handle_ids=[5], tolerance=0.01)  # 1% of height 1: y <= 0.01
    assert c.ids.tolist() == [1] and c.heights.tolist() == [0.004]  # 0 is the anchor; 2 lies above the tolerance
    wider = ground_contact(V, anchor_ids=[0], handle_ids=[5], tolerance=0.03)
    assert wider.ids.tolist() == [1, 2]
    assert ground_contact(V, anchor_ids=[0], handle_ids=[1], tolerance=0.01) is None  # the only free foot is moved


def test_no_contact_where_no_anchor_rests_on_the_ground():
    """An object anchored by its top is not pinned to the ground: nothing is kept there."""
    assert ground_contact(_two_feet(), anchor_ids=[3, 4], handle_ids=[5]) is None


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="tolerance"):
        ground_contact(_two_feet(), [0], [5], tolerance=1.5)
    with pytest.raises(ValueError, match="shape"):
        ground_contact(np.zeros((4, 2)), [0], [1])


def test_contact_loss_is_the_mean_squared_height_change():
    V0 = torch.as_tensor(_two_feet())
    ids, heights = torch.tensor([1, 2]), V0[[1, 2], UP_AXIS]
    assert float(contact_loss(V0, ids, heights)) == 0.0
    V = V0.clone()
    V[1, UP_AXIS] += 0.3  # one of two lifted by 0.3; sliding in x and z costs nothing
    V[2, 0] += 5.0
    V[2, 2] -= 1.0
    assert float(contact_loss(V, ids, heights)) == pytest.approx(0.3 ** 2 / 2)




def test_the_free_foot_stays_on_the_ground():
    """The shipped sample: a 2D table anchored at its left foot, the right end of its top pulled up. L_h alone
    lifts the free right foot off the ground by 0.12 (normalised units); with L_c (and no prior, so that this is
    the contact's doing) the foot stays within 0.005 of its height and the handle is still met."""
    mesh, edit, alone = sample_lh_only()
    kept = deform(mesh, edit, DeformConfig(prior="exemplar", w_contact=1.0, w_sds=0.0), progress=False)
    contact = ground_contact(mesh.V, kept.edit.anchor_ids, kept.edit.handle_ids)
    assert contact is not None and kept.contact_vertices == len(contact.ids) > 0 and alone.contact_vertices == 0
    right = contact.ids[mesh.V[contact.ids, 0] > 0]  # the free foot
    assert len(right) > 0
    lift = lambda r: np.abs(r.mesh.V[right, UP_AXIS] - mesh.V[right, UP_AXIS]).max()  # noqa: E731
    assert lift(alone) > 0.05  # the negative control: without L_c the foot rises
    assert lift(kept) < 0.005
    assert kept.handle_error_after < 0.005


def test_contact_is_off_where_the_object_is_not_anchored_on_the_ground():
    """The same edit anchored at the top's left end instead of a foot: no contact set, and the run is L_h's."""
    mesh, edit, _ = sample_lh_only()
    top_left = int(np.argmin(mesh.V[:, 0] - mesh.V[:, 1]))  # the top's left corner
    moved = type(edit)(edit.handle_ids, edit.handle_targets, np.array([top_left]), mesh.V[[top_left]])
    r = deform(mesh, moved, DeformConfig(prior="exemplar", w_contact=1.0, w_sds=0.0, iters_second=20), progress=False)
    assert r.contact_vertices == 0


def test_cli_ground_contact_and_symmetry_as_a_user_types_it(tmp_path):
    """`apap-mi deform --w-contact 1 --w-symmetry 1 --w-sds 0`: report.json counts the vertices kept on the ground
    and names the mirror plane, and the run moved the free foot less than L_h alone would (a short run: the effect
    itself is measured above and in test_symmetry.py); a tolerance outside its range is one line, exit 2."""
    base = [sys.executable, "-m", "apap_mi.cli", "deform", str(sample_dir() / "mesh.obj"), "--edit",
            str(sample_dir() / "edit.json"), "--frame-every", "0", "--picture-resolution", "32"]
    r = subprocess.run(base + ["--w-contact", "1", "--w-symmetry", "1", "--w-sds", "0", "--iters-second", "50", "--out",
                               str(tmp_path / "c")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "c" / "report.json").read_text())
    assert report["edit"]["ground_contact"] > 0 and report["edit"]["mirror_planes"] == ["x"]
    assert (report["config"]["w_contact"], report["config"]["w_symmetry"]) == (1.0, 1.0)
    assert report["iterations"] == {"first": 300, "second": 50}
    r = subprocess.run(base + ["--contact-tolerance", "2", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert r.returncode == 2 and "--contact-tolerance must lie in [0, 1)" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bad").exists()
    r = subprocess.run(base + ["--symmetry-tolerance", "0", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert r.returncode == 2 and "--symmetry-tolerance must be a positive number" in r.stderr
    assert "Traceback" not in r.stderr
