"""The articulated APAP-Synth family (a toy quadruped): turns that match its geometry, and the turned
Jacobians reaching the intended pose closer than ARAP and than translation-only handles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import apap_mi  # noqa: F401  (sets up libLLVM before anything imports drjit)
from apap_mi.edit import rotation_matrix
from apap_mi.geometry import face_components
from apap_mi.synth import ARTICULATED_CATEGORIES, CATEGORIES, edit_names, family, make_combined_edit, make_edits
from apap_mi.synth.animals import QUADRUPED, _feet, _head_joint, _hips, _nose, _shoulder, _toe

SEED = 26
"""A quadruped standing square (front leg straight, head not turned, tail little curled)."""

SMALL = dataclasses.replace(QUADRUPED, n_vertices=1200, max_edge=lambda p: 2 * np.pi * min(p.tail_radius, p.leg_radius) / 5)
"""The family with ~1.1k vertices instead of ~4.9k: the same shapes, built faster (tests only)."""


def test_the_quadruped_is_articulated_and_not_a_benchmark_category():
    assert "quadruped" in ARTICULATED_CATEGORIES and "quadruped" not in CATEGORIES
    assert family("quadruped") is QUADRUPED
    names = [n for n, _ in QUADRUPED.edits(QUADRUPED.sample(SEED))]
    assert names == ["leg_forward", "neck_down", "head_left", "tail_up"]
    assert all(spec.turn is not None for spec in QUADRUPED.edit_specs)


def test_steps_are_absolute_and_stay_in_range():
    p = QUADRUPED.sample(SEED)
    for name, edited, spec in QUADRUPED.edits_with_specs(p):
        change = getattr(edited, spec.param) - getattr(p, spec.param)
        assert abs(change) == pytest.approx(spec.step)  # seed 26: every step fits its range
        QUADRUPED.check(edited)
    tail = dict((n, e) for n, e in QUADRUPED.edits(p))["tail_up"]
    assert tail.tail_curl - p.tail_curl == pytest.approx(0.5 * np.pi)  # the 90° bend


def test_each_turn_is_the_rigid_motion_of_its_parts():
    """The Turn of a joint edit carries the parts' semantic points exactly as build(θ') places them."""
    p = QUADRUPED.sample(SEED)
    edits = {n: (e, s) for n, e, s in QUADRUPED.edits_with_specs(p)}
    hip = lambda q: _hips(q)[0]  # noqa: E731
    for name, point, joint in (("leg_forward", lambda q: _feet(q)[0], hip), ("leg_forward", _toe, hip),
                               ("head_left", _nose, _head_joint), ("neck_down", _nose, _shoulder),
                               ("neck_down", _head_joint, _shoulder)):
        edited, spec = edits[name]
        R = rotation_matrix(spec.turn.rotation(p, edited, spec.param))
        c = joint(p)
        np.testing.assert_allclose(point(edited), c + R @ (point(p) - c), atol=1e-12)
    # what the leg's turn leaves in place: the hips, the head
    edited, _ = edits["leg_forward"]
    np.testing.assert_allclose(np.array(_hips(edited)), np.array(_hips(p)))
    np.testing.assert_allclose(_head_joint(edited), _head_joint(p))


@pytest.fixture(scope="module")
def leg_and_twist():
    """The leg articulation and the neck twist of the small quadruped (one source, two intended shapes)."""
    return make_edits(SMALL, SEED, ["leg_forward", "head_left"])


@pytest.mark.slow
def test_edits_carry_their_turns_in_the_normalised_frame(leg_and_twist):
    leg, twist = leg_and_twist
    S = leg.source
    assert len(np.unique(face_components(S.F, len(S.V)))) == 1
    assert leg.handle_rotations.shape == (1, 3) and leg.handle_rotations[0, 2] == pytest.approx(0.6)
    assert len(leg.anchor_ids) == 3  # the three standing feet
    # the pivot: the leg's root, on its axis just below the body (within a leg radius of the surface)
    gap = np.linalg.norm(S.V - leg.handle_pivots[0], axis=1)
    assert leg.part_names[leg.labels[np.argmin(gap)]] in ("front_leg", "body")
    assert gap.min() < 1.5 * leg.params.leg_radius / np.ptp(QUADRUPED.build_raw(leg.params, remesh=False)[0], axis=0).max()
    # the twist turns about the neck's axis, out of the side view's plane
    assert abs(twist.handle_rotations[0, 2]) < 1e-12 and np.linalg.norm(twist.handle_rotations[0]) == pytest.approx(0.8)
    edit = leg.to_edit().validate(len(S.V), S.V)
    assert edit.rotating.tolist() == [True] and not leg.without_rotations().to_edit().has_rotations
    assert "head_left" not in edit_names(QUADRUPED, QUADRUPED.sample(SEED), "2d")


@pytest.mark.slow
def test_turned_jacobians_land_closer_to_the_intended_pose_than_arap_and_translation_only(leg_and_twist):
    """Leg swung 0.6 rad about its hip; L_h only (prior 'none', M = 100 FirstStage iterations).

    Every method meets the same point constraints (the toe as handle, the three standing feet as
    anchors); the turning inits also give the handle the leg's rotation. Measured on this case,
    Chamfer to build(θ') (source's normalised units): transforms 0.0073, transforms_poisson 0.0038,
    ARAP 0.0101, translation only 0.0171 (L_h) and 0.0139 (Poisson init); the source is at 0.0070.
    """
    from apap_mi.baselines import arap
    from apap_mi.config import prepare_edit
    from apap_mi.deform import DeformConfig, deform
    from apap_mi.metrics import chamfer

    leg, _ = leg_and_twist
    S, T = leg.source, leg.target
    turning, points = leg.to_edit(), leg.without_rotations().to_edit()
    d = {}
    for name, edit, init in (("transforms", turning, "transforms"), ("transforms_poisson", turning, "transforms_poisson"),
                             ("lh", points, "lh"), ("poisson", points, "poisson")):
        result = deform(S, edit, DeformConfig(prior="none", init=init, iters_first=100), progress=False)
        if name != "lh":  # translation-only L_h is still 0.1 away after 100 iterations
            assert result.handle_error_after < 0.01, (name, result.handle_error_after)
        d[name] = chamfer(result.mesh.V, S.F, T.V, T.F, n=4000)
    d["arap"] = chamfer(arap(S, prepare_edit(S, points, DeformConfig(prior="none").resolved(S, points))).V, S.F, T.V, T.F,
                        n=4000)
    assert d["transforms"] < min(d["arap"], d["lh"]), d
    assert d["transforms_poisson"] < 0.6 * min(d["arap"], d["lh"], d["poisson"]), d


@pytest.mark.slow
def test_combined_edit_has_a_handle_per_edit_and_drops_the_anchor_it_moves():
    e = make_combined_edit(SMALL, SEED, ["leg_forward", "tail_up"])
    assert e.edit_name == "leg_forward+tail_up" and len(e.handle_ids) == 2
    assert len(e.anchor_ids) == 3  # the four feet less the one the leg edit lifts
    assert e.params_edited.front_swing != e.params.front_swing and e.params_edited.tail_curl != e.params.tail_curl
    assert set(e.moving_parts) == {"front_leg", "tail"}
    assert e.to_edit().validate(len(e.source.V), e.source.V).rotating.tolist() == [True, True]


@pytest.mark.slow
def test_a_turn_about_z_has_a_side_view():
    from apap_mi.synth import make_edit

    e = make_edit(SMALL, SEED, "leg_forward", dim="2d")
    S = e.source
    assert S.is_planar and e.dim == "2d"
    assert e.handle_rotations.tolist() == [[0.0, 0.0, pytest.approx(0.6)]]
    assert e.handle_pivots[0, 2] == 0.0 and e.handle_radii[0] > 0
    assert e.to_edit().validate(len(S.V), S.V).rotating.tolist() == [True]
    with pytest.raises(ValueError, match="out of the side view's plane"):
        make_edit(SMALL, SEED, "head_left", dim="2d")
