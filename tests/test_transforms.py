"""Handle rotations carried to the Jacobians: heat geodesics, falloff weights, blending, the turned field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from apap_mi.edit import Edit, rotation_matrix
from apap_mi.geometry import PoissonSystem
from apap_mi.geometry.geodesic import HeatGeodesics
from apap_mi.transforms import (blend_rotations, falloff, handle_weights, pivot_distance, rotate_jacobians,
                                smoothstep, transformed_jacobians)
from conftest import grid_mesh, sphere_mesh


def _icosphere(subdivisions: int):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _rotating_edit(mesh, handle, anchor, omega, radius, pivot=None) -> Edit:
    return Edit([handle], mesh.V[[handle]], [anchor], mesh.V[[anchor]], handle_rotations=[omega],
                handle_pivots=None if pivot is None else [pivot], handle_radii=[radius]).validate(len(mesh.V), mesh.V)


# ----------------------------------------------------------------------------------------------
# Geodesic distances (heat method) against exact ones


def test_heat_geodesics_on_a_plane_match_euclidean_distances():
    """On a flat jittered 16x16 grid of the unit square the geodesic distance is the Euclidean one.

    Measured: mean error 0.010, max 0.052 (source at the centre), with t = h² and the mean of the
    Neumann and Dirichlet heat solutions; the bounds leave 1.5x room.
    """
    m = grid_mesh(16, jitter=0.3)
    geo = HeatGeodesics(m.V, m.F)
    for source in (int(np.argmin(np.linalg.norm(m.V, axis=1))), 0):  # the centre, a corner
        d = geo.distance(source)
        exact = np.linalg.norm(m.V - m.V[source], axis=1)
        assert d[source] == 0.0
        assert np.abs(d - exact).mean() < 0.02 and np.abs(d - exact).max() < 0.08


def test_heat_geodesics_on_a_sphere_match_great_circles():
    """Unit icosphere (642 vertices): within 2% of π of the great-circle distance (measured max 0.051)."""
    V, F = _icosphere(3)
    d = HeatGeodesics(V, F).distance(0)
    exact = np.arccos(np.clip(V @ V[0], -1.0, 1.0))
    assert np.abs(d - exact).max() < 0.02 * np.pi
    assert np.abs(d - exact).mean() < 0.03
    # the antipode is the farthest point
    assert int(np.argmax(d)) in np.flatnonzero(exact > np.pi - 0.2)


def test_heat_geodesics_do_not_cross_to_another_component():
    V, F = _icosphere(2)
    V2, F2 = np.concatenate([V, V + [3.0, 0.0, 0.0]]), np.concatenate([F, F + len(V)])
    d = HeatGeodesics(V2, F2).distance(0)
    assert np.all(np.isfinite(d[: len(V)])) and np.all(np.isinf(d[len(V):]))
    np.testing.assert_allclose(d[: len(V)], HeatGeodesics(V, F).distance(0), atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Weights


def test_falloff_is_one_up_to_the_pivot_and_zero_beyond_the_radius():
    d = np.linspace(0.0, 1.0, 101)
    w = falloff(d, 0.3, 0.4)
    assert np.all(w[d <= 0.3] == 1.0) and np.all(w[d >= 0.7] == 0.0)
    assert np.all(np.diff(w) <= 0) and w[50] == pytest.approx(1 - smoothstep(0.5))
    assert np.all(falloff(d, 0.3, 0.0) == 0.0)  # zero radius: no influence at all
    assert falloff(np.array([np.inf]), 0.0, 1.0)[0] == 0.0  # another component


def test_weights_lie_in_unit_interval_and_vary_smoothly_over_the_surface():
    m = sphere_mesh(3)
    top = int(np.argmax(m.V[:, 1]))
    r = 0.5
    e = _rotating_edit(m, top, int(np.argmin(m.V[:, 1])), [0.0, 0.0, 1.0], r)
    (w,) = handle_weights(m.V, m.F, e)
    assert w.min() == 0.0 and w.max() <= 1.0 and w.max() > 0.9
    d = HeatGeodesics(m.V, m.F).distance(top)[m.F].mean(axis=1)
    assert np.all(w[d >= r] == 0.0)
    # adjacent faces: the weight changes at most by the smoothstep's slope (1.5 / r) times their distance
    # (x 1.5: the heat method's distances are not exactly 1-Lipschitz)
    E = np.sort(np.concatenate([m.F[:, [0, 1]], m.F[:, [1, 2]], m.F[:, [2, 0]]]), axis=1)
    face_of_edge = {}
    pairs = []
    for f, key in zip(np.tile(np.arange(len(m.F)), 3), map(tuple, E)):
        if key in face_of_edge:
            pairs.append((face_of_edge[key], f))
        face_of_edge[key] = f
    a, b = np.array(pairs).T
    c = m.V[m.F].mean(axis=1)
    jump = np.abs(w[a] - w[b])
    assert np.all(jump <= 1.5 * (1.5 / r) * np.linalg.norm(c[a] - c[b], axis=1))


def test_pivot_moves_where_the_fade_starts():
    """With the pivot at the far end of a strip, every face up to it turns fully."""
    m = grid_mesh(12)
    handle, far = int(np.argmax(m.V[:, 1] + 1e-3 * m.V[:, 0])), int(np.argmin(m.V[:, 1] + 1e-3 * m.V[:, 0]))
    d = HeatGeodesics(m.V, m.F).distance(handle)
    delta = pivot_distance(d, m.V, m.V[far], tolerance=1e-3)
    assert delta == d[far]
    # a pivot off the surface: the distance to the surface nearest it
    assert pivot_distance(d, m.V, m.V[far] + [0.0, 0.0, 0.05], tolerance=1e-3) == d[far]
    e = _rotating_edit(m, handle, far, [0.0, 0.0, 0.5], 0.2, pivot=m.V[far])
    (w,) = handle_weights(m.V, m.F, e)
    h = np.linalg.norm(m.V[m.F[:, [1, 2, 0]]] - m.V[m.F], axis=2).mean()  # the tolerance handle_weights uses
    near = pivot_distance(d, m.V, m.V[far], tolerance=h)
    assert near <= delta and np.all(w[d[m.F].mean(axis=1) <= near] == 1.0)
    assert np.mean(w == 1.0) > 0.9  # all but the faces around the far corner


def test_single_handle_blend_is_the_slerp_from_the_identity():
    from scipy.spatial.transform import Rotation, Slerp

    omega = np.array([0.4, -1.1, 0.7])
    w = np.linspace(0.0, 1.0, 7)
    R = rotation_matrix(blend_rotations(w[None], omega[None]))
    reference = Slerp([0.0, 1.0], Rotation.from_rotvec([np.zeros(3), omega]))(w).as_matrix()
    np.testing.assert_allclose(R, reference, atol=1e-12)


def test_handles_sharing_a_face_are_normalised():
    omegas = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -0.5]])
    W = np.array([[1.0, 0.5, 0.2, 0.0], [1.0, 0.0, 0.6, 0.0]])
    omega = blend_rotations(W, omegas)
    # two full weights share the face; a total below 1 keeps the rest for the identity
    np.testing.assert_allclose(omega[:, 2], [0.5 * 1.0 + 0.5 * -0.5, 0.5, 0.2 - 0.3, 0.0], atol=1e-15)
    assert np.all(omega[:, :2] == 0.0)
    assert blend_rotations(np.zeros((0, 4)), np.zeros((0, 3))).shape == (4, 3)


# ----------------------------------------------------------------------------------------------
# The turned Jacobian field through the Poisson solve


def test_identity_rotation_and_zero_radius_give_back_the_source_exactly():
    m = sphere_mesh(2)
    top, bottom = int(np.argmax(m.V[:, 1])), int(np.argmin(m.V[:, 1]))
    system = PoissonSystem(m.V, m.F, [bottom])
    J0 = system.J0.numpy()
    for e in (Edit([top], m.V[[top]], [bottom], m.V[[bottom]]),  # no rotation
              Edit([top], m.V[[top]], [bottom], m.V[[bottom]], handle_rotations=[[0.0, 0.0, 1.0]], handle_radii=[0.0])):
        J = transformed_jacobians(m.V, m.F, e, J0)
        assert np.array_equal(J, J0)
        np.testing.assert_allclose(system.solve(torch.as_tensor(J)).numpy(), m.V, atol=1e-10)
    assert np.array_equal(rotate_jacobians(J0, np.zeros((len(m.F), 3))), J0)


def test_one_rotation_with_weight_one_everywhere_gives_the_rotated_mesh():
    m = sphere_mesh(2)
    anchor = int(np.argmin(m.V[:, 1]))
    system = PoissonSystem(m.V, m.F, [anchor])
    omega = np.array([0.3, -0.5, 0.8])
    J = rotate_jacobians(system.J0.numpy(), blend_rotations(np.ones((1, len(m.F))), omega[None]))
    V = system.solve(torch.as_tensor(J)).numpy()
    rotated = (m.V - m.V[anchor]) @ rotation_matrix(omega).T + m.V[anchor]  # about the anchor, which stays
    np.testing.assert_allclose(V, rotated, atol=1e-10)


def test_a_planar_mesh_turns_in_its_plane():
    m = grid_mesh(10)
    top, bottom = int(np.argmax(m.V[:, 1] + 1e-3 * m.V[:, 0])), int(np.argmin(m.V[:, 1]))
    e = _rotating_edit(m, top, bottom, [0.0, 0.0, 1.2], 0.8)
    system = PoissonSystem(m.V, m.F, [bottom])
    J = transformed_jacobians(m.V, m.F, e, system.J0.numpy())
    assert np.all(J[:, 2, :] == 0.0)  # dz/dx stays 0
    V = system.solve(torch.as_tensor(J)).numpy()
    assert np.all(V[:, 2] == 0.0)
    # the handle's corner turned counter-clockwise about z: its edge direction rotated towards -x
    assert not np.allclose(V, m.V)


# ----------------------------------------------------------------------------------------------
# The turning inits in Alg. 1, and the command line


def _limb(tmp_path=None):
    """An elongated ellipsoid along z (length 1.3, radius 0.15 in file units), normalised; written when asked."""
    from apap_mi.geometry import Mesh, load_mesh, normalize, save_obj

    V, F = _icosphere(3)
    mesh = Mesh(V * [0.15, 0.15, 0.65], F, name="limb")
    if tmp_path is None:
        return normalize(mesh)
    save_obj(mesh, tmp_path / "limb.obj", input_units=False)
    return load_mesh(tmp_path / "limb.obj")


def _bend(mesh) -> Edit:
    """Top end turned 90° about y, fading out over 0.25 below the middle; target where that turn takes it."""
    from apap_mi.edit import edit_from_dict

    to_in = mesh.normalization.to_input
    top, bottom = to_in(mesh.V[np.argmax(mesh.V[:, 2])]), to_in(mesh.V[np.argmin(mesh.V[:, 2])])
    return edit_from_dict({"handles": [{"position": top.tolist(), "rotation": [0.0, np.pi / 2, 0.0],
                                        "pivot": [0.0, 0.0, 0.0], "radius": 0.25}],
                           "anchors": [{"position": bottom.tolist()}]}, mesh)


def test_turning_inits_start_from_the_turned_field():
    from apap_mi.deform import DeformConfig, build_problem, initial_state, poisson_init

    m = _limb()
    e = _bend(m)
    config = DeformConfig(prior="none", init="transforms").resolved(m, e)
    p = build_problem(m, e, config)
    state = initial_state(p, config)
    assert state.stage == 1  # L_h from the turned J_0
    J_T = transformed_jacobians(m.V, m.F, p.edit_used, p.system.J0.numpy())
    assert np.array_equal(state.J.numpy(), J_T) and not np.allclose(J_T, p.system.J0.numpy())
    config = DeformConfig(prior="none", init="transforms_poisson").resolved(m, e)
    state = initial_state(p, config)
    assert state.stage == 2  # the handles are met by the hard-constraint solve
    V = p.system.solve(state.J, p.T_a).numpy()
    np.testing.assert_allclose(V[e.handle_ids], e.handle_targets, atol=1e-8)
    # without rotations the turning inits are 'lh' and 'poisson'
    plain = Edit(e.handle_ids, e.handle_targets, e.anchor_ids, e.anchor_targets)
    p0 = build_problem(m, plain, config)
    assert np.array_equal(initial_state(p0, dataclasses.replace(config, init="transforms")).J.numpy(), p0.system.J0.numpy())
    np.testing.assert_array_equal(initial_state(p0, config).J.numpy(),
                                  poisson_init(m, p0.edit_used, p0.system.G, p0.system.M))
    with pytest.warns(UserWarning, match="used only with init='transforms'"):
        initial_state(p, dataclasses.replace(config, init="lh"))


def test_cli_deform_with_init_transforms(tmp_path):
    """`apap-mi deform limb.obj --edit bend.json --init transforms --prior none` as a user types it."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from apap_mi.geometry import load_mesh

    m = _limb(tmp_path)
    to_in = m.normalization.to_input
    top, bottom = np.argmax(m.V[:, 2]), np.argmin(m.V[:, 2])
    (tmp_path / "bend.json").write_text(json.dumps(
        {"handles": [{"position": to_in(m.V[top]).tolist(), "rotation": [0, 1.5708, 0], "pivot": [0, 0, 0], "radius": 0.25}],
         "anchors": [{"position": to_in(m.V[bottom]).tolist()}]}))
    apap_mi = str(Path(sys.executable).with_name("apap-mi"))
    run = subprocess.run([apap_mi, "deform", str(tmp_path / "limb.obj"), "--edit", str(tmp_path / "bend.json"),
                          "--init", "transforms", "--prior", "none", "--iters-first", "20", "--frame-every", "0",
                          "--picture-resolution", "64", "--out", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["method"] == "L_h only (transforms init)" and report["config"]["init"] == "transforms"
    V = load_mesh(tmp_path / "run" / "deformed.obj", normalise=False).V
    # the upper end now lies along x: its axis turned by about 90°
    upper = to_in(m.V)[:, 2] > 0.45
    axis = V[upper].mean(axis=0) - V[np.abs(to_in(m.V)[:, 2]) < 0.1].mean(axis=0)
    assert abs(axis[0]) > 3 * abs(axis[2]), axis
