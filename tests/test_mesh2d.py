"""Image -> textured 2D mesh, and benchmark-style edit suggestion."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

import apap_mi  # noqa: F401
from apap_mi.edit import read_edit_json, read_keypoints
from apap_mi.geometry import MeshError, face_components, load_mesh
from apap_mi.mesh2d import (
    EditSuggestionConfig,
    Mesh2DConfig,
    clean_mask,
    foreground_mask,
    image_to_mesh,
    mesh_from_mask,
    polygon_is_simple,
    rings_are_simple,
    suggest_edits,
    triangle_angles,
)


def star_rgba(H: int = 150, W: int = 190) -> np.ndarray:
    """(H, W, 4) uint8: a smooth three-lobed shape in alpha; colour R = column / W, G = row / H."""
    r, c = np.mgrid[0:H, 0:W] + 0.5
    y, x = r - 0.52 * H, c - 0.47 * W
    theta = np.arctan2(y, x)
    inside = np.hypot(x, y) < 0.33 * min(H, W) * (1 + 0.25 * np.cos(3 * theta))
    img = np.zeros((H, W, 4), np.uint8)
    img[..., 0] = np.floor(255 * c / W)
    img[..., 1] = np.floor(255 * r / H)
    img[..., 2] = 90
    img[..., 3] = np.where(inside, 255, 0)
    return img


def coverage(mesh, shape) -> np.ndarray:
    """(H, W) bool: pixels whose centre lies in a triangle of the mesh (mapped back to pixels)."""
    from skimage.draw import polygon

    H, W = shape
    X = mesh.normalization.to_input(mesh.V)
    rows, cols = H - X[:, 1] - 0.5, X[:, 0] - 0.5  # pixel centre (i, j) sits at x = j + 0.5, y = H - i - 0.5
    out = np.zeros(shape, bool)
    for f in mesh.F:
        rr, cc = polygon(rows[f], cols[f], shape=shape)
        out[rr, cc] = True
    return out


def iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def boundary_vertices(F) -> np.ndarray:
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    e, n = np.unique(E, axis=0, return_counts=True)
    return np.unique(e[n == 1])


@pytest.fixture
def star_png(tmp_path):
    path = tmp_path / "three_lobes.png"
    Image.fromarray(star_rgba()).save(path)
    return path


def test_mesh_follows_alpha_outline_with_quality_triangles(star_png):
    img = star_rgba()
    mesh, mask = image_to_mesh(star_png, config=Mesh2DConfig(n_vertices=600))
    assert mesh.log[0] == "foreground from alpha"
    assert np.array_equal(mask, img[..., 3] > 0)  # the shape is solid: cleaning keeps it as is
    assert iou(coverage(mesh, mask.shape), mask) > 0.95
    assert triangle_angles(mesh.V, mesh.F).min() >= 30.0 - 1e-6  # smooth outline: no exception corners
    assert face_components(mesh.F, len(mesh.V)).max() == 0
    assert mesh.is_planar and mesh.has_texture
    assert np.isclose(np.ptp(mesh.V, axis=0).max(), 1.0)
    assert np.allclose(0.5 * (mesh.V.min(0) + mesh.V.max(0)), 0.0, atol=1e-12)
    assert 0.7 * 600 < len(mesh.V) < 1.3 * 600
    e1, e2 = mesh.V[mesh.F[:, 1]] - mesh.V[mesh.F[:, 0]], mesh.V[mesh.F[:, 2]] - mesh.V[mesh.F[:, 0]]
    assert np.all(np.cross(e1, e2)[:, 2] > 0)  # every triangle faces +z, where the picture is seen from


def test_texture_is_the_image_upright(star_png):
    img = star_rgba().astype(np.float32) / 255.0
    H, W = img.shape[:2]
    mesh, mask = image_to_mesh(star_png, config=Mesh2DConfig(n_vertices=600))
    inner = np.setdiff1d(np.arange(len(mesh.V)), boundary_vertices(mesh.F))
    # the UV of each vertex, through FTC, sampled with the OBJ convention (v = 0 is the bottom row)
    uv = np.zeros((len(mesh.V), 2))
    uv[mesh.F.ravel()] = mesh.TC[mesh.FTC.ravel()]
    tex = mesh.texture[np.floor((1 - uv[inner, 1]) * H).astype(int), np.floor(uv[inner, 0] * W).astype(int)]
    # the image at the vertex's place in the picture
    X = mesh.normalization.to_input(mesh.V[inner])
    at = img[np.floor(H - X[:, 1]).astype(int), np.floor(X[:, 0]).astype(int), :3]
    assert np.array_equal(tex, at)
    # upright: red grows to the right (+x), green (row) grows downwards (-y)
    assert np.corrcoef(tex[:, 0], mesh.V[inner, 0])[0, 1] > 0.99
    assert np.corrcoef(tex[:, 1], mesh.V[inner, 1])[0, 1] < -0.99


def test_photo_on_white_background():
    from skimage.data import horse  # a real silhouette: True = white background

    bg = horse()
    rgb = np.where(bg[..., None], 1.0, np.array([0.45, 0.3, 0.2])).astype(np.float32)
    rgb += np.random.default_rng(0).normal(0, 0.02, rgb.shape).astype(np.float32)  # sensor noise
    cfg = Mesh2DConfig(n_vertices=800)
    mask, cue = foreground_mask(np.clip(rgb, 0, 1), None, cfg)
    assert cue == "white background"
    assert iou(mask, ~bg) > 0.98
    mesh = mesh_from_mask(rgb, mask, cfg)
    assert iou(coverage(mesh, mask.shape), ~bg) > 0.95
    assert face_components(mesh.F, len(mesh.V)).max() == 0
    # Triangle meets the bound everywhere except next to outline corners sharper than about 60 degrees
    ang = triangle_angles(mesh.V, mesh.F)
    b = boundary_vertices(mesh.F)
    corner = np.zeros(len(mesh.V))
    for i in b:  # outline interior angle = sum of the triangle angles at a boundary vertex
        corner[i] = ang[mesh.F == i].sum()
    bad = ang.min(axis=1) < cfg.min_angle - 1e-6
    sharp = np.zeros(len(mesh.V), bool)
    sharp[b[corner[b] < 60.0]] = True
    assert np.all(sharp[mesh.F[bad]].any(axis=1))
    assert bad.mean() < 0.01


def test_real_graphic_on_white():
    from skimage.data import logo  # opaque RGBA: the alpha carries no mask, the white background does

    img = logo()
    rgb = img[..., :3].astype(np.float32) / 255
    mask, cue = foreground_mask(rgb, img[..., 3] / 255.0, Mesh2DConfig())
    assert cue == "white background"
    from scipy import ndimage

    labels, _ = ndimage.label(~np.all(rgb > 0.92, axis=-1))
    sizes = np.bincount(labels.ravel())[1:]
    biggest = labels == 1 + np.argmax(sizes)
    assert iou(mask, ndimage.binary_fill_holes(biggest)) > 0.98  # the largest piece of the logo
    mesh = mesh_from_mask(rgb, mask, Mesh2DConfig(n_vertices=500))
    assert iou(coverage(mesh, mask.shape), mask) > 0.95
    assert face_components(mesh.F, len(mesh.V)).max() == 0


def euler_characteristic(F) -> int:
    E = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    return int(F.max() + 1 - len(E) + len(F))


@pytest.mark.parametrize("category,holes", [("table", 0), ("chair", 0), ("stool", 2), ("mug", 1)])
def test_render_of_synth_object(category, holes):
    from apap_mi.synth import family
    from apap_mi.synth.raster import Window, render, silhouette

    fam = family(category)
    obj = fam.build(fam.sample(0), remesh=False)
    img = render(obj, 256)  # side view, unlit part colours on white
    sil = silhouette(obj.V, obj.F, Window(-0.6, -0.6, 1.2), 256)  # the render's default window
    cfg = Mesh2DConfig(n_vertices=800, keep_holes=True)
    mask, cue = foreground_mask(img, None, cfg)
    assert cue == "white background" and iou(mask, sil) > 0.98
    mesh = mesh_from_mask(img, mask, cfg)
    assert iou(coverage(mesh, mask.shape), sil) > 0.95
    assert face_components(mesh.F, len(mesh.V)).max() == 0
    assert euler_characteristic(mesh.F) == 1 - holes  # a disc with `holes` holes
    assert triangle_angles(mesh.V, mesh.F).min() >= 30.0 - 1e-6


def test_holes_are_filled_by_default():
    H, W = 120, 140
    r, c = np.mgrid[0:H, 0:W] + 0.5
    d = np.hypot(r - 60, c - 70)
    ring = (d < 45) & (d > 20)
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., :3], rgba[..., 3] = 120, np.where(ring, 255, 0)
    rgb, alpha = rgba[..., :3] / 255.0, rgba[..., 3] / 255.0
    filled, _ = foreground_mask(rgb, alpha, Mesh2DConfig())
    assert np.array_equal(filled, d < 45)
    mesh = mesh_from_mask(rgb, filled, Mesh2DConfig(n_vertices=500))
    assert euler_characteristic(mesh.F) == 1
    cfg = Mesh2DConfig(n_vertices=500, keep_holes=True)
    kept, _ = foreground_mask(rgb, alpha, cfg)
    assert np.array_equal(kept, ring)
    mesh = mesh_from_mask(rgb, kept, cfg)
    assert euler_characteristic(mesh.F) == 0 and iou(coverage(mesh, (H, W)), ring) > 0.95


def test_mask_cleaning_keeps_one_solid_object():
    H, W = 120, 160
    r, c = np.mgrid[0:H, 0:W]
    disc = np.hypot(r - 60, c - 70) < 40
    hole = np.hypot(r - 55, c - 75) < 10
    raw = disc & ~hole
    raw[10:22, 130:150] = True  # a second, smaller object
    raw[[5, 100, 110], [10, 20, 150]] = True  # single-pixel specks
    raw[60, 110:140] = True  # a one-pixel hair sticking out of the disc
    rgb = np.where(raw[..., None], 0.3, 0.99).astype(np.float32)
    mask, _ = foreground_mask(rgb, None, Mesh2DConfig())
    assert iou(mask, disc) > 0.99
    assert not mask[10:22, 130:150].any() and not mask[60, 115:140].any()
    assert mask[hole].all()
    with pytest.raises(MeshError, match="empty"):
        clean_mask(np.zeros((32, 32), bool), Mesh2DConfig())


def test_user_mask_file(tmp_path):
    H, W = 100, 140
    rgb = np.random.default_rng(1).uniform(0, 1, (H, W, 3))  # no alpha and no plain background
    Image.fromarray((rgb * 255).astype(np.uint8)).save(tmp_path / "noise.png")
    r, c = np.mgrid[0:H, 0:W]
    m = ((r - 50) / 35) ** 2 + ((c - 70) / 55) ** 2 < 1
    Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "mask.png")
    mesh, mask = image_to_mesh(tmp_path / "noise.png", tmp_path / "mask.png", Mesh2DConfig(n_vertices=400))
    assert np.array_equal(mask, m)
    assert iou(coverage(mesh, (H, W)), m) > 0.95
    Image.fromarray(m[:, :-1].astype(np.uint8) * 255).save(tmp_path / "small.png")
    with pytest.raises(ValueError, match="size"):
        image_to_mesh(tmp_path / "noise.png", tmp_path / "small.png")


def test_polygon_simplicity():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1.0]])
    collinear = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [3, 1], [0, 1.0]])  # straight runs are fine
    folded = np.array([[0, 0], [2, 0], [1, 0], [3, 0], [3, 1], [0, 1.0]])  # an edge doubling back
    assert polygon_is_simple(square) and polygon_is_simple(collinear)
    assert not polygon_is_simple(bowtie) and not polygon_is_simple(folded)
    hole = 0.25 + 0.5 * square
    assert rings_are_simple([square, hole]) and not rings_are_simple([square, hole + 0.5])  # a hole poking out


def test_suggested_edits(star_png):
    mesh, _ = image_to_mesh(star_png, config=Mesh2DConfig(n_vertices=600))
    cfg = EditSuggestionConfig(magnitude=(0.1, 0.2), seed=3)
    edits = suggest_edits(mesh, 3, cfg)
    V, F = mesh.V, mesh.F
    # anchor: the vertex nearest the centre of mass (area-weighted triangle centroids)
    area = 0.5 * np.abs(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])[:, 2])
    com = (area[:, None] * V[F].mean(1)).sum(0) / area.sum()
    b = boundary_vertices(F)
    outline = coverage(mesh, (150, 190))
    for e in edits:
        assert e.anchor_ids.tolist() == [int(np.argmin(np.linalg.norm(V - com, axis=1)))]
        assert np.array_equal(e.anchor_targets, V[e.anchor_ids])
        assert e.handle_ids[0] in b and e.region_radius == 0.01
        d = e.handle_targets[0] - V[e.handle_ids[0]]
        assert 0.1 <= np.linalg.norm(d) <= 0.2 and d[2] == 0
        # outward: the target lies outside the object
        x, y, _ = mesh.normalization.to_input(e.handle_targets[0])
        i, j = int(150 - y), int(x)
        assert not (0 <= i < 150 and 0 <= j < 190) or not outline[i, j]
    h = V[[e.handle_ids[0] for e in edits]]
    assert min(np.linalg.norm(h[i] - h[j]) for i in range(3) for j in range(i)) > 0.3  # spread out
    again = suggest_edits(mesh, 3, cfg)
    assert all(np.array_equal(a.handle_targets, b.handle_targets) for a, b in zip(edits, again))


def test_suggest_edits_rejects_3d(sphere):
    with pytest.raises(MeshError, match="planar"):
        suggest_edits(sphere, 2)


def test_config_checks():
    with pytest.raises(ValueError, match="min_angle"):
        Mesh2DConfig(min_angle=40)
    with pytest.raises(ValueError, match="n_vertices"):
        Mesh2DConfig(n_vertices=3)


def run_mesh2d(argv: list[str]) -> int:
    """The `apap-mi mesh2d` command, parsed as the CLI does (without importing every other command)."""
    import argparse

    from apap_mi.commands import mesh2d

    parser = argparse.ArgumentParser(prog="apap-mi")
    mesh2d.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["mesh2d", *argv])
    return args.func(args)


def test_command_writes_bench_layout(star_png, tmp_path):
    out = tmp_path / "three_lobes_0000"
    assert run_mesh2d([str(star_png), "--out", str(out), "--object", "three-lobed shape",
                       "--vertices", "500", "--suggest-edits", "2", "--seed", "5"]) == 0
    assert json.loads((out / "metadata.json").read_text()) == {"object_name": "three-lobed shape"}
    ref, _ = image_to_mesh(star_png, config=Mesh2DConfig(n_vertices=500))
    mesh = load_mesh(out / "mesh.obj")
    assert mesh.object_name == "three-lobed shape"
    assert np.array_equal(mesh.F, ref.F) and np.allclose(mesh.V, ref.V, atol=1e-7)
    assert np.allclose(mesh.TC, ref.TC, atol=1e-8)
    assert np.abs(mesh.texture - ref.texture).max() <= 0.5 / 255 + 1e-6
    assert np.array_equal(np.asarray(Image.open(out / "mask.png")) > 0, star_rgba()[..., 3] > 0)
    want = suggest_edits(ref, 2, EditSuggestionConfig(seed=5))
    for i, w in enumerate(want):
        kp = out / "keypoints" / f"{i:04d}"
        e = read_keypoints(kp / "user_single_keypoints.txt", kp / "constraint_single_keypoints.txt", mesh)
        assert np.array_equal(e.handle_ids, w.handle_ids) and np.array_equal(e.anchor_ids, w.anchor_ids)
        assert np.allclose(e.handle_targets, w.handle_targets, atol=1e-7)
        j = read_edit_json(out / "edits" / f"{i:04d}.json", mesh)
        assert np.array_equal(j.handle_ids, w.handle_ids) and np.array_equal(j.anchor_ids, w.anchor_ids)
        assert np.allclose(j.handle_targets, w.handle_targets, atol=1e-7) and j.region_radius == 0.01
