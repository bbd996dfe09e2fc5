"""APAP-Synth: families build one watertight manifold; edits move the right part; the command's layout."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import apap_mi  # noqa: F401  (sets up libLLVM before anything imports drjit)
from apap_mi.geometry import face_components
from apap_mi.synth import CATEGORIES, edit_names, family, make_edit, make_edits, ranges
from apap_mi.geometry.mesh import boundary_vertices


def _min_angles_deg(V, F):
    """(F,) smallest interior angle of each triangle, from the law of cosines."""
    a = np.linalg.norm(V[F[:, 1]] - V[F[:, 2]], axis=1)
    b = np.linalg.norm(V[F[:, 2]] - V[F[:, 0]], axis=1)
    c = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1)
    A = np.arccos(np.clip((b**2 + c**2 - a**2) / (2 * b * c), -1, 1))
    B = np.arccos(np.clip((a**2 + c**2 - b**2) / (2 * a * c), -1, 1))
    return np.degrees(np.minimum(np.minimum(A, B), np.pi - A - B))


def _signed_volume(V, F):
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def _distance_to_surface(X, V, F):
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(np.atleast_2d(X).astype(np.float64), V, F)[0])


def test_categories_cover_everyday_objects():
    assert len(CATEGORIES) >= 8 and len(set(CATEGORIES)) == len(CATEGORIES)
    for name in CATEGORIES:
        fam = family(name)
        assert fam.name == name and isinstance(fam.object_name, str) and fam.object_name
        assert dataclasses.is_dataclass(fam.params_type) and len(fam.edit_specs) >= 2
    with pytest.raises(KeyError, match="table"):
        family("spaceship")


@pytest.mark.parametrize("name", CATEGORIES)
def test_sampling_is_deterministic_and_within_the_declared_ranges(name):
    fam = family(name)
    assert fam.sample(7) == fam.sample(7)
    assert fam.sample(7) != fam.sample(8)
    for seed in range(20):
        p = fam.sample(seed)
        for field, (lo, hi) in ranges(fam.params_type).items():
            assert lo <= getattr(p, field) <= hi, (field, getattr(p, field), lo, hi)
        for edit_name, edited in fam.edits(p):
            changed = [f for f in ranges(fam.params_type) if getattr(edited, f) != getattr(p, f)]
            assert len(changed) == 1, (edit_name, changed)  # one meaningful parameter per edit
            fam.check(edited)  # θ' stays plausible


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", CATEGORIES)
def test_family_builds_one_connected_watertight_manifold(name, seed):
    import trimesh

    fam = family(name)
    mesh = fam.build(fam.sample(seed))
    V, F = mesh.V, mesh.F
    assert 2000 <= len(V) <= 20000, len(V)
    assert len(np.unique(face_components(F, len(V)))) == 1
    # edge-manifold, closed and consistently oriented: each directed edge once, and its reverse once
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = E[:, 0] * len(V) + E[:, 1]
    assert len(np.unique(key)) == len(key)
    assert np.isin(E[:, 1] * len(V) + E[:, 0], key).all()
    # vertex-manifold: Euler characteristic of one closed orientable surface is 2 - 2g, g >= 0
    n_edges = len(key) // 2
    chi = len(V) - n_edges + len(F)
    assert chi <= 2 and chi % 2 == 0
    assert trimesh.Trimesh(V, F, process=False).is_volume  # an independent check
    assert _signed_volume(V, F) > 0  # normals point outwards
    # normalised like any input: largest extent 1, centred at the origin
    lo, hi = V.min(axis=0), V.max(axis=0)
    assert np.max(hi - lo) == pytest.approx(1.0) and np.allclose(0.5 * (lo + hi), 0.0, atol=1e-12)
    # well-shaped triangles and part colours
    assert _min_angles_deg(V, F).min() > 15.0
    # every part shows on the surface in its own colour, and no other colour appears
    part_colors = {tuple(np.float32(c) for c in part.color) for part in fam.parts(fam.sample(seed))}
    assert {tuple(c) for c in mesh.colors} == part_colors
    assert mesh.object_name == fam.object_name


def test_build_is_deterministic():
    fam = family("table")
    a, b = fam.build(fam.sample(3)), fam.build(fam.sample(3))
    assert np.array_equal(a.V, b.V) and np.array_equal(a.F, b.F) and np.array_equal(a.colors, b.colors)


def test_exact_union_matches_the_remeshed_build():
    from apap_mi.metrics import chamfer

    fam = family("chair")
    p = fam.sample(2)
    exact, remeshed = fam.build(p, remesh=False), fam.build(p)
    assert len(np.unique(face_components(exact.F, len(exact.V)))) == 1
    # the remesher projects onto the union: both describe the same surface up to rounded edges
    assert chamfer(exact.V, exact.F, remeshed.V, remeshed.F, n=4000) < 2e-3


def test_parts_have_distinct_colours():
    fam = family("floor_lamp")
    mesh = fam.build(fam.sample(0))
    assert len(np.unique(mesh.colors, axis=0)) == 3  # base, pole, shade


@pytest.mark.parametrize("name", CATEGORIES)
def test_edit_handle_lies_on_the_moving_part_and_the_anchor_stays(name):
    fam = family(name)
    first = edit_names(fam, fam.sample(0), "3d")[0]
    e = make_edit(name, 0, first)
    h, a = e.handle_id, e.anchor_id
    assert e.part_names[e.labels[h]] in e.moving_parts
    assert h != a
    mean_edge = np.linalg.norm(e.target.V[e.target.F[:, 0]] - e.target.V[e.target.F[:, 1]], axis=1).mean()
    # the handle moves by a visible amount, onto the target shape's surface
    assert np.linalg.norm(e.handle_targets[0] - e.source.V[h]) > 0.02
    assert _distance_to_surface(e.handle_targets[0], e.target.V, e.target.F)[0] < mean_edge
    # the anchor is where the target shape still has surface: it does not move
    assert _distance_to_surface(e.anchor_positions[0], e.target.V, e.target.F)[0] < 0.5 * mean_edge
    assert np.array_equal(e.anchor_positions[0], e.source.V[a])


def test_target_is_expressed_in_the_source_frame():
    fam = family("table")
    p = fam.sample(4)
    name = "taller" if "taller" in edit_names(fam, p) else "shorter"
    e = make_edit("table", 4, name)
    V_raw = fam.build_raw(p)[0]
    scale = 1.0 / np.max(np.ptp(V_raw, axis=0))  # the source's metres -> unit cube
    # feet stay on the source's floor; the top rises by exactly the change of height, in source units
    assert e.target.V[:, 1].min() == pytest.approx(e.source.V[:, 1].min(), abs=1e-6)
    rise = e.target.V[:, 1].max() - e.source.V[:, 1].max()
    assert rise == pytest.approx((e.params_edited.height - e.params.height) * scale, rel=1e-3)
    # x and z are untouched by a height edit (a renormalised target would have been shrunk)
    assert np.ptp(e.target.V[:, 0]) == pytest.approx(np.ptp(e.source.V[:, 0]), rel=1e-3)


def test_edits_along_the_view_direction_are_not_offered_in_2d():
    fam = family("table")
    p = fam.sample(0)
    names3, names2 = edit_names(fam, p, "3d"), edit_names(fam, p, "2d")
    depth = [n for n in names3 if n in ("deeper", "shallower")]
    assert depth and not set(depth) & set(names2)
    with pytest.raises(KeyError, match="available"):
        make_edit("table", 0, "upside_down")


def test_planar_edit_is_a_textured_2d_mesh_with_the_edit_projected():
    names = edit_names(family("mug"), family("mug").sample(0), "2d")
    (e,) = make_edits("mug", 0, [n for n in names if n.startswith("handle_")], dim="2d")
    S, T = e.source, e.target
    assert S.is_planar and T.is_planar and e.dim == "2d"
    assert np.max(np.ptp(S.V, axis=0)) == pytest.approx(1.0)
    assert _min_angles_deg(S.V, S.F).min() > 20.0
    assert len(np.unique(face_components(S.F, len(S.V)))) == 1
    # the handle's ring shows as a hole: two boundary loops (outline and hole)
    boundary = boundary_vertices(S.F, len(S.V))
    E = np.sort(np.concatenate([S.F[:, [0, 1]], S.F[:, [1, 2]], S.F[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(E, axis=0, return_counts=True)
    loops = face_components(np.column_stack([uniq[counts == 1], uniq[counts == 1][:, 0]]), len(S.V))
    assert len(np.unique(loops[boundary])) == 2
    # texture and colours from the parts
    assert S.has_texture and S.TC.min() >= 0 and S.TC.max() <= 1 and S.texture.shape[2] == 3
    assert len(np.unique(np.round(S.colors, 3), axis=0)) >= 2
    # the handle: an outline vertex on the moving part, displaced in the plane
    h = e.handle_id
    assert boundary[h] and e.part_names[e.labels[h]] in e.moving_parts
    assert e.handle_targets[0, 2] == 0.0 and np.linalg.norm(e.handle_targets[0] - S.V[h]) > 0.01
    T_boundary = T.V[boundary_vertices(T.F, len(T.V))]
    assert np.linalg.norm(T_boundary - e.handle_targets[0], axis=1).min() < 0.02


@pytest.mark.parametrize("method", ["silhouette", "image"])
def test_side_view_area_matches_the_table_front(method):
    from apap_mi.geometry.mesh import double_areas, unit_box
    from apap_mi.synth import PlanarConfig, planar_from_mesh

    fam = family("table")
    p = fam.sample(6)
    exact = fam.build(p, remesh=False)
    view = planar_from_mesh(exact, config=PlanarConfig(method=method, n_vertices=1500))
    # front view: the top (width x thickness) and two legs (front and back legs coincide)
    metres2 = p.width * p.top_thickness + 2 * p.leg_thickness * (p.height - p.top_thickness)
    scale = unit_box(fam.build_raw(p, remesh=False)[0]).scale * view.frame.scale
    area = 0.5 * double_areas(view.mesh.V, view.mesh.F).sum()
    assert area == pytest.approx(metres2 * scale**2, rel=1e-6 if method == "silhouette" else 0.03)
    assert view.mesh.is_planar and _min_angles_deg(view.mesh.V, view.mesh.F).min() > 20.0


def test_synth_command_writes_the_apap_bench_layout(tmp_path):
    import argparse

    from apap_mi.bench import load_bench
    from apap_mi.commands import synth as synth_command
    from apap_mi.edit import read_edit_json, read_keypoints
    from apap_mi.geometry import load_mesh

    fam = family("bookshelf")
    # the subcommand's own parser (the full CLI also imports every other command's dependencies)
    parser = argparse.ArgumentParser(prog="apap-mi")
    synth_command.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["synth", "--out", str(tmp_path), "--categories", "bookshelf", "--per-category", "1",
                              "--seed", "2", "--dim", "both", "--manifest", "--methods", "apap", "arap"])
    assert args.func(args) == 0
    items = {item.name: item for item in load_bench(tmp_path)}
    from apap_mi.batch import read_manifest  # --manifest: one `apap-mi batch` run per (edit, method)

    runs = read_manifest(tmp_path / "manifest.jsonl")
    assert [r.name for r in runs] == [f"{item.name}_{e.id}_{m}" for item in items.values() for e in item.edits
                                      for m in ("apap", "arap")]
    assert {(r.handles, r.anchors) for r in runs} == {(e.handles_file.resolve(), e.anchors_file.resolve())
                                                      for item in items.values() for e in item.edits}
    assert set(items) == {"bookshelf_0002", "bookshelf_0002_2d"}
    for folder, dim in (("bookshelf_0002", "3d"), ("bookshelf_0002_2d", "2d")):
        item = items[folder]
        meta = json.loads((tmp_path / folder / "metadata.json").read_text())
        assert meta["object_name"] == "bookshelf" and meta["category"] == "bookshelf" and meta["dim"] == dim
        assert meta["theta"] == dataclasses.asdict(fam.sample(2))
        expected = {e.edit_name: e for e in make_edits("bookshelf", 2, dim=dim)}
        assert [e.id for e in item.edits] == sorted(expected) and len(expected) >= 2
        mesh = load_mesh(item.mesh_path)
        assert len(mesh.V) == len(expected[item.edits[0].id].source.V)
        for bench_edit in item.edits:
            e = expected[bench_edit.id]
            assert meta["edits"][bench_edit.id]["theta_edited"] == dataclasses.asdict(e.params_edited)
            edit = read_keypoints(bench_edit.handles_file, bench_edit.anchors_file, mesh)
            assert np.array_equal(edit.handle_ids, e.handle_ids) and np.array_equal(edit.anchor_ids, e.anchor_ids)
            assert np.allclose(edit.handle_targets, e.handle_targets, atol=1e-6)
            by_position = read_edit_json(bench_edit.handles_file.parent / "edit.json", mesh)
            assert np.array_equal(by_position.handle_ids, e.handle_ids)
            target = load_mesh(bench_edit.handles_file.parent / "target.obj", normalise=False)
            assert np.allclose(target.V, e.target.V, atol=1e-6)


def test_seed_splits_are_disjoint():
    """GIQA references, prior training, benchmark and validation edits never share a seed."""
    from apap_mi.synth import benchmark as b

    splits = [b.TRAIN_SEEDS, b.REFERENCE_SEEDS, b.BENCHMARK_SEEDS, b.VALIDATION_SEEDS]
    for i, a in enumerate(splits):
        for c in splits[i + 1:]:
            assert a.stop <= c.start  # in order and disjoint
    assert (b.BENCHMARK_SEED_START, b.VALIDATION_SEED_START) == (b.BENCHMARK_SEEDS.start, b.VALIDATION_SEEDS.start)


def test_benchmark_edits_use_the_benchmark_seeds_and_extend_each_other():
    from apap_mi.synth.benchmark import BENCHMARK_SEEDS, REFERENCE_SEEDS, VALIDATION_SEEDS, benchmark_edits

    short, long = benchmark_edits("2d", 4), benchmark_edits("2d", 11)
    assert long[:4] == short  # a longer benchmark extends a shorter one
    assert len({e.id for e in long}) == 11
    assert len({e.category for e in long}) >= 9  # categories in turn
    for e in long:
        assert e.seed in BENCHMARK_SEEDS and e.id == f"2d_{e.category}_{e.seed}_{e.edit_name}"
        fam = family(e.category)
        assert e.edit_name in edit_names(fam, fam.sample(e.seed), "2d")
    validation = benchmark_edits("3d", 2, ["table"], first_seed=VALIDATION_SEEDS.start)
    assert [e.seed for e in validation] == [VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + 1]
    with pytest.raises(ValueError, match="benchmark seeds"):
        benchmark_edits("3d", 1, first_seed=REFERENCE_SEEDS.start)


def test_benchmark_edit_builds_the_named_edit():
    from apap_mi.synth.benchmark import benchmark_edits

    (e,) = benchmark_edits("3d", 1, ["stool"])
    built = e.build()
    assert (built.category, built.seed, built.edit_name, built.dim) == (e.category, e.seed, e.edit_name, e.dim)
    assert np.array_equal(built.handle_targets, make_edit(e.category, e.seed, e.edit_name, "3d").handle_targets)


def _imports(path) -> set[str]:
    """Modules ``path`` imports anywhere (also inside functions), as dotted names."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_synth_and_metrics_have_no_import_cycle():
    """A module of apap_mi.synth or apap_mi.metrics never imports, even lazily, what imports it."""
    from pathlib import Path

    root = Path(apap_mi.__file__).parent
    files = {}
    for package in ("synth", "metrics"):
        for f in sorted((root / package).glob("*.py")):
            name = f"apap_mi.{package}" + ("" if f.stem == "__init__" else f".{f.stem}")
            files[name] = f
    graph = {name: {m for m in _imports(f) if m in files and m != name} for name, f in files.items()}

    def reaches(start, goal, seen=()):
        return any(m == goal or (m not in seen and reaches(m, goal, (*seen, m))) for m in graph[start])

    cycles = [name for name in graph if reaches(name, name)]
    assert not cycles, f"import cycles through {cycles}"


@pytest.mark.slow
@pytest.mark.parametrize("name", CATEGORIES)
def test_every_edit_of_more_samples_builds_a_closed_manifold_target(name):
    from apap_mi.synth.primitives import remesh_problem

    for seed in range(2, 6):
        for e in make_edits(name, seed, dim="3d"):
            for mesh in (e.source, e.target):
                assert 2000 <= len(mesh.V) <= 20000
                assert len(np.unique(face_components(mesh.F, len(mesh.V)))) == 1
                h = np.median(np.linalg.norm(mesh.V[mesh.F[:, 1]] - mesh.V[mesh.F[:, 0]], axis=1))
                assert remesh_problem(mesh.V, mesh.F, h) is None
            assert e.part_names[e.labels[e.handle_id]] in e.moving_parts
