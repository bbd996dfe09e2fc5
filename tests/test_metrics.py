"""Plausibility metrics: identities, analytic references, monotone growth with distortion, brute force."""

from __future__ import annotations

import numpy as np
import pytest

import apap_mi  # noqa: F401  (sets up libLLVM before anything imports drjit)
from apap_mi.geometry import Mesh
from apap_mi.metrics import (
    CHAMFER_SAMPLES,
    GIQA_K,
    FamilyFitConfig,
    TorchFeatures,
    canonical_renders,
    chamfer,
    default_features,
    edit_metrics,
    family_distance,
    family_reference_features,
    family_reference_images,
    folder_reference_features,
    giqa_of_shape,
    giqa_renders,
    giqa_scores,
    giqa_side_view,
    handle_error,
    knn_giqa,
    sample_surface,
    silhouette_iou_distance,
    to_8bit,
    unit_box,
)
from apap_mi.synth import family, planar_from_mesh
from apap_mi.synth.raster import Window, rasterize


def _grid(n: int, x0=0.0, y0=0.0, size=1.0, z=0.0):
    """An n x n square grid of side ``size`` at (x0, y0) in the plane z: V (V, 3), F (F, 3)."""
    t = np.linspace(0.0, 1.0, n + 1)
    X, Y = np.meshgrid(t, t, indexing="ij")
    V = np.column_stack([x0 + size * X.ravel(), y0 + size * Y.ravel(), np.full(X.size, z)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return V, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def _bend(V: np.ndarray, amount: float) -> np.ndarray:
    out = V.copy()
    out[:, 0] += amount * (V[:, 1] + 0.5) ** 2
    return out


def test_handle_error_is_the_mean_distance():
    rng = np.random.default_rng(0)
    V = rng.standard_normal((50, 3))
    ids = np.array([3, 10, 42])
    assert handle_error(V, ids, V[ids]) == 0.0
    D = rng.standard_normal((3, 3))
    assert handle_error(V, ids, V[ids] + D) == pytest.approx(np.mean([np.sqrt((d**2).sum()) for d in D]))


def test_surface_samples_lie_on_the_surface_uniformly_by_area():
    # two right triangles of areas 1/2 and 3/2 (the second three times larger)
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [3, 1, 0], [6, 0, 0]], dtype=float)
    F = np.array([[0, 1, 2], [3, 5, 4]])
    X = sample_surface(V, F, 20000, seed=3)
    assert np.allclose(X[:, 2], 0)
    in_first = (X[:, 0] >= 0) & (X[:, 1] >= 0) & (X[:, 0] + X[:, 1] <= 1 + 1e-12)
    in_second = (X[:, 0] >= 3) & (X[:, 1] >= 0) & ((X[:, 0] - 3) / 3 + X[:, 1] <= 1 + 1e-12)
    assert (in_first | in_second).all()
    assert in_first.mean() == pytest.approx(0.25, abs=0.015)
    assert np.array_equal(X, sample_surface(V, F, 20000, seed=3))


def test_chamfer_is_zero_for_the_same_surface_and_exact_for_parallel_planes():
    V, F = _grid(8)
    assert chamfer(V, F, V, F, n=2000) < 1e-12  # zero up to the rounding of point-triangle distances
    V_fine, F_fine = _grid(21)  # the same square, triangulated differently
    assert chamfer(V, F, V_fine, F_fine, n=2000) < 1e-12
    # every point of one square is exactly delta from the other
    for delta in (0.01, 0.1, 0.3):
        assert chamfer(V, F, V + [0, 0, delta], F, n=2000) == pytest.approx(delta, rel=1e-9)


def test_chamfer_grows_with_a_distortion():
    fam = family("mug")
    mesh = fam.build(fam.sample(0), remesh=False)
    values = [chamfer(mesh.V, mesh.F, _bend(mesh.V, s), mesh.F, n=3000) for s in (0.0, 0.02, 0.05, 0.1, 0.2)]
    assert values[0] < 1e-12 and np.all(np.diff(values) > 0), values


def test_rasterizer_covers_the_triangle_area_and_keeps_the_front():
    R = 200
    P = np.array([[20.0, 30.0], [180.0, 40.0], [60.0, 170.0]])
    face, bary = rasterize(P, np.array([[0, 1, 2]]), np.zeros(3), R)
    area = 0.5 * abs((P[1, 0] - P[0, 0]) * (P[2, 1] - P[0, 1]) - (P[1, 1] - P[0, 1]) * (P[2, 0] - P[0, 0]))
    assert (face == 0).sum() == pytest.approx(area, rel=0.01)
    hit = face == 0
    assert np.allclose(bary[hit].sum(axis=1), 1.0) and (bary[hit] >= -1e-9).all()
    # two overlapping triangles: the one with larger depth wins wherever both cover a pixel
    P2 = np.vstack([P, P + 10.0])
    F2 = np.array([[0, 1, 2], [3, 4, 5]])
    near_second, _ = rasterize(P2, F2, np.array([0, 0, 0, 1, 1, 1.0]), R)
    near_first, _ = rasterize(P2, F2, np.array([1, 1, 1, 0, 0, 0.0]), R)
    both = (near_second >= 0) & (near_first >= 0) & (near_second != near_first)
    assert both.any()
    assert (near_second[both] == 1).all() and (near_first[both] == 0).all()


def test_silhouette_iou_distance_matches_the_analytic_overlap():
    V, F = _grid(4)
    assert silhouette_iou_distance((V, F), (V, F)) == 0.0
    previous = 0.0
    for shift in (0.1, 0.25, 0.5, 0.75):
        d = silhouette_iou_distance((V, F), (V + [shift, 0, 0], F), resolution=400)
        # unit squares overlapping by 1 - s: IoU = (1 - s) / (1 + s)
        assert d == pytest.approx(1 - (1 - shift) / (1 + shift), abs=0.01)
        assert d > previous
        previous = d


def test_silhouette_distance_grows_with_a_distortion_of_a_2d_mesh():
    fam = family("bottle")
    view = planar_from_mesh(fam.build(fam.sample(1), remesh=False))
    M = view.mesh
    values = [silhouette_iou_distance(M, M.with_vertices(_bend(M.V, s)), 256) for s in (0.0, 0.05, 0.1, 0.2)]
    assert values[0] == 0.0 and np.all(np.diff(values) > 0), values


def test_family_distance_is_small_for_members_and_grows_with_distortion():
    fam = family("table")
    p = fam.sample(5)
    mesh = fam.build(p)
    config = FamilyFitConfig(n_candidates=6, max_evals=30)
    member = family_distance(mesh, "table", [p], config=config)
    assert member.distance < 2e-3  # only the remeshing separates build(θ) from the exact union
    assert member.evaluations <= 6 + 1 + 30 + 2  # candidates, the start, one local search (+ its simplex)
    bent = [family_distance(mesh.with_vertices(_bend(mesh.V, s)), "table", [p], config=config).distance for s in (0.2, 0.5)]
    assert member.distance < bent[0] < bent[1], (member.distance, bent)
    # a member of another family is far from every table
    lamp = family("floor_lamp")
    assert family_distance(lamp.build(lamp.sample(0), remesh=False), "table", config=config).distance > 5 * bent[0]


def test_family_distance_in_2d_uses_silhouettes():
    fam = family("sofa")
    p = fam.sample(1)
    M = planar_from_mesh(fam.build(p, remesh=False)).mesh
    config = FamilyFitConfig(n_candidates=4, max_evals=20)
    member = family_distance(M, "sofa", [p], config=config)
    bent = family_distance(M.with_vertices(_bend(M.V, 0.4)), "sofa", [p], config=config)
    assert member.distance < 0.02 < bent.distance


@pytest.mark.parametrize("planar", [False, True])
def test_family_distance_is_the_best_of_one_search_per_start(planar):
    """The reported measure: the minimum over the searches from each start, each as run alone."""
    fam = family("stool")
    theta = fam.sample(20000)
    theta_edited = fam.edits(theta)[0][1]
    mesh = fam.build(theta, remesh=False)
    if planar:
        mesh = planar_from_mesh(mesh).mesh
    mesh = mesh.with_vertices(_bend(mesh.V, 0.2))
    config = FamilyFitConfig(n_candidates=3, max_evals=8, n_samples=300, resolution=256)
    alone = [family_distance(mesh, "stool", [start], config) for start in (theta, theta_edited)]
    both = family_distance(mesh, "stool", [theta, theta_edited], config)
    best = min(alone, key=lambda f: f.distance)
    assert both.distance == best.distance and both.params == best.params
    assert both.evaluations < sum(f.evaluations for f in alone)  # the samples are scored once
    none = family_distance(mesh, "stool", [], config)  # no start: one search from the samples alone
    assert np.isfinite(none.distance) and none.evaluations < both.evaluations


def test_unit_box_is_scale_and_translation_free():
    rng = np.random.default_rng(3)
    V = rng.standard_normal((40, 3)) * np.array([2.0, 0.5, 1.0])
    B = unit_box(V, planar=False)
    assert np.ptp(B, axis=0).max() == pytest.approx(1.0)
    assert np.allclose(B.min(axis=0) + B.max(axis=0), 0.0)  # centred
    assert np.allclose(unit_box(3.7 * V + np.array([1.0, -2.0, 5.0]), planar=False), B)
    assert np.allclose(unit_box(B, planar=False), B)  # idempotent
    P = unit_box(V, planar=True)
    assert np.array_equal(P[:, 2], V[:, 2])  # the plane's normal is left alone
    assert np.ptp(P[:, :2], axis=0).max() == pytest.approx(1.0)


def test_edit_metrics_are_the_single_metrics():
    """One table row is handle error, Chamfer and 1 - IoU to the intended shape, and the distance to the family."""
    from apap_mi.edit import Edit
    from apap_mi.synth import PlanarConfig

    fam = family("stool")
    theta = fam.sample(20000)
    theta_edited = fam.edits(theta)[0][1]
    side_view = lambda p: planar_from_mesh(fam.build(p, remesh=False), config=PlanarConfig(n_vertices=300)).mesh  # noqa: E731
    source, target = side_view(theta), side_view(theta_edited)
    V = _bend(source.V, 0.1)
    V[:, 2] = 0.0
    edit = Edit(np.array([0]), V[[0]], np.array([1]), source.V[[1]], 0.01)  # met by V: handle error 0
    fit = FamilyFitConfig(n_candidates=2, max_evals=5, n_samples=200, resolution=128)
    row = edit_metrics(source, V, edit, target, "stool", [theta, theta_edited], fit)
    assert row["handle_error"] == 0.0
    assert row["chamfer_to_intended"] == chamfer(V, source.F, target.V, target.F, n=CHAMFER_SAMPLES)
    assert row["iou_distance_to_intended"] == silhouette_iou_distance(source.with_vertices(V), target)
    expected = family_distance(source.with_vertices(V), "stool", [theta, theta_edited], fit)
    assert row["family_distance"] == expected.distance
    assert set(edit_metrics(source, V)) == set()  # nothing known, nothing reported
    assert set(edit_metrics(target, target.V, category="stool", fit=fit)) == {"family_distance", "family_fit_seconds"}


def _brute_force_giqa(Q, R, k):
    scores = []
    for q in Q:
        d = sorted(sum(abs(a - b) for a, b in zip(q, r)) for r in R)  # L1, one reference at a time
        scores.append(sum(1.0 / x for x in d[:k]))
    return np.array(scores)


def test_knn_giqa_matches_a_brute_force_computation():
    rng = np.random.default_rng(1)
    Q, R = rng.standard_normal((7, 5)), rng.standard_normal((30, 5))
    for k in (1, 4, 12):
        assert np.allclose(knn_giqa(Q, R, k=k), _brute_force_giqa(Q, R, k))
    # closer to the reference set scores higher
    near, far = R[:3] + 0.01, R[:3] + 3.0
    assert (knn_giqa(near, R, k=3) > knn_giqa(far, R, k=3)).all()
    with pytest.raises(ValueError, match="reference"):
        knn_giqa(Q, R[:5], k=12)
    with pytest.raises(ValueError, match="same D"):
        knn_giqa(Q, R[:, :4])


def test_default_features_rank_renders_of_the_family_above_noise():
    fam = family("chair")
    renders = lambda seeds: np.concatenate([canonical_renders(fam.build(fam.sample(s), remesh=False), 64)[:1] for s in seeds])
    reference = renders(range(100, 116))
    queries = renders([3, 4])
    noise = np.random.default_rng(0).random((2, 64, 64, 3)).astype(np.float32)
    other = family("floor_lamp")
    lamps = np.concatenate([canonical_renders(other.build(other.sample(s), remesh=False), 64)[:1] for s in (0, 1)])
    s_chairs = giqa_scores(queries, reference, k=12)
    s_noise = giqa_scores(noise, reference, k=12)
    s_lamps = giqa_scores(lamps, reference, k=12)
    assert s_chairs.min() > s_lamps.max() > s_noise.max()
    f = default_features(queries)
    assert f.shape[0] == 2 and np.array_equal(f, default_features(queries.transpose(0, 3, 1, 2)))


def test_canonical_renders():
    fam = family("mug")
    mesh = fam.build(fam.sample(0), remesh=False)
    views = canonical_renders(mesh, 48)
    assert views.shape == (4, 48, 48, 3)
    assert not np.allclose(views[0], views[1])  # the handle turns with the views
    flat = canonical_renders(planar_from_mesh(mesh).mesh, 48)
    assert flat.shape == (1, 48, 48, 3)


def test_torch_features_wrap_a_user_network(tmp_path):
    import torch

    class MeanColour(torch.nn.Module):  # stands in for InceptionV3's pool layer
        def forward(self, x):
            return x.mean(dim=(2, 3))

    images = np.random.default_rng(2).random((3, 16, 16, 3)).astype(np.float32)
    extractor = TorchFeatures(MeanColour(), size=16, scale=255.0, batch_size=2)
    expected = images.reshape(3, -1, 3).mean(axis=1) * 255.0
    assert np.allclose(extractor(images), expected, atol=1e-4)
    path = tmp_path / "net.pt"
    torch.jit.script(MeanColour()).save(str(path))
    scripted = TorchFeatures.from_torchscript(path, size=16, scale=255.0)
    assert np.allclose(scripted(images), expected, atol=1e-4)
    assert giqa_scores(images, np.concatenate([images] * 4), k=4, extractor=extractor).shape == (3,)


def test_metrics_accept_meshes():
    V, F = _grid(3)
    mesh = Mesh(V=V, F=F)
    assert silhouette_iou_distance(mesh, mesh) == 0.0
    assert Window.around(V).size == pytest.approx(1.1)


def test_giqa_renders_score_the_shape_not_its_size_or_place():
    fam = family("chair")
    mesh = fam.build(fam.sample(2), remesh=False)
    views = giqa_renders(mesh, planar=False, resolution=32)
    assert views.shape == (4, 32, 32, 3)
    moved = mesh.with_vertices(2.5 * mesh.V + np.array([0.3, -1.0, 0.2]))
    assert np.abs(giqa_renders(moved, planar=False, resolution=32) - views).max() < 1e-5
    flat = planar_from_mesh(mesh).mesh
    assert giqa_renders(flat.with_vertices(0.5 * flat.V), planar=True, resolution=32).shape == (1, 32, 32, 3)


def test_reference_side_view_looks_like_the_2d_mesh_it_scores():
    """The GIQA references of 2D edits (side views of exact builds) match the renders of the 2D meshes."""
    from apap_mi.synth import PlanarConfig

    fam = family("chair")
    p = fam.sample(20000)
    exact = fam.build(p, remesh=False)
    ref = giqa_side_view(exact)[0]
    mine = giqa_renders(planar_from_mesh(fam.build(p), config=PlanarConfig(n_vertices=600)).mesh, planar=True)[0]
    assert np.abs(ref - mine).mean() < 0.03  # outline pixels differ, the picture is the same
    other = giqa_side_view(fam.build(fam.sample(20001), remesh=False))[0]
    assert np.abs(other - mine).mean() > 2 * np.abs(ref - mine).mean()  # and another chair does differ


def test_family_reference_set_uses_the_reference_seeds():
    from apap_mi.synth.benchmark import REFERENCE_SEEDS

    fam = family("stool")
    images = family_reference_images("stool", "2d", 3, resolution=32)
    assert images.shape == (3, 1, 32, 32, 3)
    first = giqa_side_view(fam.build(fam.sample(REFERENCE_SEEDS.start), remesh=False), 32)
    assert np.array_equal(images[0], first)
    assert family_reference_images("stool", "3d", 2, resolution=32).shape == (2, 4, 32, 32, 3)
    feats = family_reference_features("stool", "2d", 3, default_features, resolution=32)
    assert np.array_equal(feats[0], default_features(images[:, 0]))
    with pytest.raises(ValueError, match="reference seeds"):
        family_reference_images("stool", "2d", len(REFERENCE_SEEDS) + 1)


def test_giqa_of_shape_scores_each_view_as_an_8bit_picture():
    rng = np.random.default_rng(4)
    images = rng.random((4, 32, 32, 3)).astype(np.float32)
    reference = np.stack([default_features(rng.random((GIQA_K, 32, 32, 3))) for _ in range(4)])
    mean, views = giqa_of_shape(images, reference)
    pictures = to_8bit(images).astype(np.float32) / 255.0
    expected = [knn_giqa(default_features(pictures[v:v + 1]), reference[v])[0] for v in range(4)]
    assert views == pytest.approx(expected, rel=1e-12) and mean == pytest.approx(np.mean(expected), rel=1e-12)
    assert giqa_of_shape(to_8bit(images), reference) == (mean, views)  # saved renders score the same
    single, front = giqa_of_shape(images, reference[:1])  # pictures: only the front view is scored
    assert front == views[:1] and single == views[0]


def test_folder_reference_features_composite_over_white(tmp_path):
    from PIL import Image

    Image.new("RGBA", (10, 10), (0, 0, 0, 0)).save(tmp_path / "clear.png")
    Image.new("RGB", (20, 20), (255, 0, 0)).save(tmp_path / "red.jpg")
    (tmp_path / "notes.txt").write_text("not a picture")
    mean_colour = lambda images: images.reshape(len(images), -1, 3).mean(axis=1)  # noqa: E731
    feats = folder_reference_features(tmp_path, mean_colour, resolution=8)
    assert feats.shape == (1, 2, 3)
    assert np.allclose(feats[0, 0], 1.0) and np.allclose(feats[0, 1], [1.0, 0.0, 0.0], atol=0.01)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no images"):
        folder_reference_features(tmp_path / "empty", mean_colour)
