"""Differentiable renderer: gradients against finite differences, torch composition, determinism, kernel
reuse, camera conventions, markers, scene templates and the `apap-mi render` command.

Images are tiny (32 px) so every test runs in seconds; the renderers share one configuration where they
can, so that Dr.Jit compiles each kernel once.
"""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

import apap_mi  # noqa: F401  (libLLVM before drjit)
from apap_mi.geometry.mesh import Mesh, save_obj
from apap_mi.render import Renderer, annotate, load_scene, render_template_views, rig_views
from apap_mi.render.scenes import SCENES_DIR

RES, SPP = 32, 16
BLUE = (0.1, 0.2, 0.9)


@pytest.fixture(autouse=True)
def _free_scenes():
    """Free each test's scenes before the next: Dr.Jit lays out kernels by the Mitsuba objects alive, so
    renderers built in the same state reuse compiled kernels."""
    yield
    gc.collect()


def pattern_texture(n: int = 64) -> np.ndarray:
    """(n, n, 3) smooth texture, warm against the blue background, varying in both directions."""
    y, x = np.mgrid[0:n, 0:n] / n
    return np.stack([0.6 + 0.3 * np.sin(4 * np.pi * x), 0.5 + 0.3 * np.cos(6 * np.pi * y), 0.1 + 0 * x], -1).astype(np.float32)


def grid_square(width: float, height: float, center=(0.0, 0.0), n: int = 2, texture=None,
                seam: bool = False) -> Mesh:
    """A planar n x n grid in z = 0, UVs spanning [0, 1]^2 (v up). With ``seam`` every face has its own
    texcoords (same values), as along the seams of a UV atlas."""
    gx, gy = np.linspace(-width / 2, width / 2, n), np.linspace(-height / 2, height / 2, n)
    X, Y = np.meshgrid(gx, gy)
    V = np.stack([X.ravel() + center[0], Y.ravel() + center[1], np.zeros(n * n)], 1)
    TC = np.stack([(X.ravel() + width / 2) / width, (Y.ravel() + height / 2) / height], 1)
    F = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            F += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    F = np.array(F)
    if seam:
        TC, FTC = TC[F.ravel()], np.arange(3 * len(F)).reshape(-1, 3)
    else:
        FTC = F.copy()
    return Mesh(V=V, F=F, TC=TC, FTC=FTC, texture=texture if texture is not None else pattern_texture())


def square(texture=None) -> Mesh:
    """The 2D test mesh: a 0.5 x 0.7 rectangle, 5 x 5 vertices, a UV seam along every interior edge
    (a mesh whose vertices were split there would show those edges to the projective integrator as
    outline: +6% on the silhouette test below). Its vertical edges lie at pixels 9.5 and 25.5 of the
    '2d' view, so sub-pixel steps stay inside one pixel column."""
    return grid_square(0.5, 0.7, center=(9.5 / RES - 0.25, 0.0123), n=5, texture=texture, seam=True)


def cube(center, side: float, color) -> Mesh:
    """A closed, outward-oriented cube with one vertex colour."""
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    V = (c - 0.5) * side + np.asarray(center)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(V=V, F=F, colors=np.tile(np.asarray(color, dtype=np.float32), (8, 1)))


def textured_cube(side: float) -> Mesh:
    """The cube at the origin with the pattern texture on each face (UV seams along every edge)."""
    c = cube((0.0, 0.0, 0.0), side, (1.0, 1.0, 1.0))
    TC = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    FTC = np.tile(np.array([[0, 1, 2], [0, 2, 3]]), (6, 1))  # faces come in pairs (a, b, c), (a, c, d)
    return Mesh(V=c.V, F=c.F, TC=TC, FTC=FTC, texture=pattern_texture())


def translation_gradients(renderer: Renderer, V0: torch.Tensor, losses, seeds) -> np.ndarray:
    """AD derivative of each loss w.r.t. translating all vertices along +x, one backward per render."""
    out = []
    for loss in losses:
        per_seed = []
        for seed in seeds:
            V = V0.clone().requires_grad_()
            rgb, mask = renderer(V, seed=seed, background=BLUE)
            loss(rgb, mask).backward()
            per_seed.append(V.grad[:, 0].sum().item())
        out.append(np.mean(per_seed))
    return np.array(out)


def translation_fd(renderer: Renderer, V0: torch.Tensor, losses, seeds, h: float) -> np.ndarray:
    """Central differences of each loss, common random numbers (same seed at +h and -h)."""
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=V0.dtype)
    acc = np.zeros(len(losses))
    with torch.no_grad():
        for seed in seeds:
            plus = renderer(V0 + h * ex, seed=seed, background=BLUE)
            minus = renderer(V0 - h * ex, seed=seed, background=BLUE)
            acc += [(loss(*plus) - loss(*minus)).item() / (2 * h) for loss in losses]
    return acc / len(seeds)


RAMP_RGB = torch.linspace(0, 1, RES)[None, :, None] * torch.tensor([1.0, 0.5, -0.7])
RAMP = torch.linspace(0, 1, RES)[None, :]


def loss_rgb(rgb, mask):
    return (rgb * RAMP_RGB).sum()


def loss_mask(rgb, mask):
    return (mask * RAMP).sum()


# ------------------------------------------------------------------------------------------------
# Gradients


def test_silhouette_gradients_match_finite_differences():
    """A textured rectangle over a blue background moved sideways: the whole derivative of the
    ramp-weighted mask, and most of the image's, comes from the outline.

    Tolerance 5%: with these sample counts the measured standard errors are ~1% (AD, 2 seeds x 16 spp)
    and ~0.5% (FD, 24 seeds), the measured errors 1.1% (image) and 1.6% (mask). The failure modes
    are larger: a Gaussian film filter with sample_border gave +27%, vertices split along the UV seams
    +6% on the image term, and a non-projective integrator misses the outline term entirely.
    """
    mesh = square()
    renderer = Renderer(mesh, "2d", resolution=RES, spp=SPP)
    V0 = torch.tensor(mesh.V)
    losses = [loss_rgb, loss_mask]
    ad = translation_gradients(renderer, V0, losses, seeds=[0, 1])
    fd = translation_fd(renderer, V0, losses, seeds=range(100, 124), h=0.45 / RES)
    # analytic value of the mask term: 22.4 rows x (16 px / 31) ramp step x 32 px per unit
    assert fd[1] == pytest.approx(0.7 * RES * (16 / (RES - 1)) * RES, rel=0.03)
    np.testing.assert_allclose(ad, fd, rtol=0.05)

    # The same test with the plain `direct` integrator (no silhouette term) fails by far.
    plain = Renderer(mesh, "2d", resolution=RES, spp=SPP, integrator="direct")
    ad_plain = translation_gradients(plain, V0, [loss_mask], seeds=[0])
    assert abs(ad_plain[0] - fd[1]) > 0.5 * abs(fd[1])


def test_texture_moving_inside_the_mesh_matches_finite_differences():
    """The 9 interior vertices of the grid move sideways, the outline stays: only the texture moves in
    the image (continuous derivative, through the barycentric coordinates of the per-corner UVs).

    Tolerance 4%: the standard errors are ~0.9% (AD, 4 seeds) and ~0.7% (FD, 8 seeds); a texture
    derivative that is missing or mirrored is off by 100% or more."""
    mesh = square()
    renderer = Renderer(mesh, "2d", resolution=RES, spp=SPP)
    lo, hi = mesh.V.min(axis=0), mesh.V.max(axis=0)
    inner = ((mesh.V[:, :2] > lo[:2] + 1e-9) & (mesh.V[:, :2] < hi[:2] - 1e-9)).all(axis=1)
    interior = torch.tensor(inner, dtype=torch.float64)
    assert interior.sum() == 9
    V0 = torch.tensor(mesh.V)
    W = torch.rand(RES, RES, 3, generator=torch.Generator().manual_seed(0))

    def loss(V, seed):
        rgb, _ = renderer(V, seed=seed, background=BLUE, need_mask=False)
        return (rgb * W).sum()

    ad = []
    for seed in range(4):
        V = V0.clone().requires_grad_()
        loss(V, seed).backward()
        ad.append((V.grad[:, 0] * interior).sum().item())
    h = 0.3 / RES
    shift = torch.zeros_like(V0)
    shift[:, 0] = h * interior
    with torch.no_grad():
        fd = [(loss(V0 + shift, s) - loss(V0 - shift, s)).item() / (2 * h) for s in range(100, 108)]
    assert np.mean(ad) == pytest.approx(np.mean(fd), rel=0.04)
    assert abs(np.mean(fd)) > 10.0  # the pattern does move


def open_hemisphere(rings: int = 6, segments: int = 16, r: float = 0.3) -> Mesh:
    """The lower half of a sphere of radius r about (0.0113, 0.0071, 0), open at z = 0 towards the '2d'
    camera, so that camera sees only its inside; faces oriented outwards (as ``orient_faces`` turns
    them), UVs projected along z, the pattern texture."""
    V = [[0.0, 0.0, -r]]
    for i in range(1, rings + 1):
        theta = 0.5 * np.pi * i / rings
        V += [[r * np.sin(theta) * np.cos(phi), r * np.sin(theta) * np.sin(phi), -r * np.cos(theta)]
              for phi in 2 * np.pi * np.arange(segments) / segments]
    F = [[0, 1 + (j + 1) % segments, 1 + j] for j in range(segments)]
    for i in range(rings - 1):
        for j in range(segments):
            a, b = 1 + i * segments + j, 1 + i * segments + (j + 1) % segments
            F += [[a, b + segments, a + segments], [a, b, b + segments]]
    V = np.array(V) + [0.0113, 0.0071, 0.0]  # edges off the pixel grid
    TC = (V[:, :2] - V[:1, :2]) / (2 * r) + 0.5
    return Mesh(V=V, F=np.array(F), TC=TC, FTC=np.array(F), texture=pattern_texture())


def test_open_mesh_seen_from_behind_shows_its_texture_and_gradients_match():
    """An open hemisphere seen from inside: with one-sided emitters its inside is black; two-sided it
    shows the texture, and the outline derivative (texture against the blue background) matches finite
    differences.

    Tolerance 5%, as the square's test (measured: 0.8% on the image term, 0.1% on the mask). The
    one-sided renderer is the negative control twice: black inside, and its AD misses its own finite
    differences by a factor 2.3 (Mitsuba's outline term evaluates an open boundary's emitter from the
    front, so one-sided emitters seen from behind get the outline of a front face).
    """
    mesh = open_hemisphere()
    renderers = {sides: Renderer(mesh, "2d", resolution=RES, spp=SPP, two_sided=sides) for sides in (True, False)}
    V0 = torch.tensor(mesh.V)
    with torch.no_grad():
        (rgb, mask), (rgb_one, mask_one) = (renderers[sides](V0, background=BLUE) for sides in (True, False))
    inside = mask == 1.0
    assert inside.sum() > 100 and torch.equal(mask_one, mask)  # the mask is two-sided either way
    seen = rgb[inside].numpy()
    texture = pattern_texture().reshape(-1, 3)
    assert np.all(seen >= texture.min(axis=0) - 1e-4) and np.all(seen <= texture.max(axis=0) + 1e-4)
    assert seen[:, 0].std() > 0.05 and seen[:, 1].std() > 0.05  # the pattern, not one colour
    assert rgb_one[inside].abs().max() == 0.0  # one-sided: black

    ad = translation_gradients(renderers[True], V0, [loss_rgb, loss_mask], seeds=[0, 1])
    fd = translation_fd(renderers[True], V0, [loss_rgb, loss_mask], seeds=range(100, 112), h=0.45 / RES)
    np.testing.assert_allclose(ad, fd, rtol=0.05)
    ad_one = translation_gradients(renderers[False], V0, [loss_rgb], seeds=[0])
    fd_one = translation_fd(renderers[False], V0, [loss_rgb], seeds=range(100, 104), h=0.45 / RES)
    assert abs(ad_one[0] - fd_one[0]) > 0.5 * abs(fd_one[0])  # the outline term of the black inside is wrong


@pytest.fixture()
def square_renderer():
    mesh = square()
    return mesh, Renderer(mesh, "2d", resolution=RES, spp=SPP)


def test_composes_with_torch_ops_before_and_after(square_renderer):
    """theta -> V (torch) -> render (Dr.Jit) -> composite and loss (torch): theta.grad is the chain rule
    through V.grad."""
    mesh, renderer = square_renderer
    V0 = torch.tensor(mesh.V)
    D = torch.tensor(np.random.default_rng(0).normal(size=mesh.V.shape))
    target = torch.rand(RES, RES, 3, generator=torch.Generator().manual_seed(1))
    background = torch.tensor([0.3, 0.8, 0.2])

    def loss_of(V):
        rgb, mask = renderer(V, seed=5)
        image = rgb + (1.0 - mask)[..., None] * background  # torch composite after the render
        return ((image - target) ** 2).mean()

    theta = torch.tensor(0.01, dtype=torch.float64, requires_grad=True)
    loss_of(V0 + theta * D).backward()
    V = (V0 + 0.01 * D).requires_grad_()
    loss_of(V).backward()
    assert theta.grad is not None and torch.isfinite(theta.grad)
    assert theta.grad.item() == pytest.approx((V.grad * D).sum().item(), rel=1e-5)
    assert V.grad.abs().sum() > 0


def test_deterministic_and_backward_after_other_renders(square_renderer):
    """Same seed, same image and gradient, even when other renders (another positions, a picture)
    happen between a render and its backward pass."""
    mesh, renderer = square_renderer
    V0 = torch.tensor(mesh.V)

    def loss(rgb, mask):
        return (rgb * RAMP_RGB).sum() + (mask * RAMP).sum()

    Va = V0.clone().requires_grad_()
    rgb_a, mask_a = renderer(Va, seed=3, background=BLUE)
    loss(rgb_a, mask_a).backward()

    Va2 = V0.clone().requires_grad_()
    Vb = (V0 * 1.2).requires_grad_()
    rgb_a2, mask_a2 = renderer(Va2, seed=3, background=BLUE)
    rgb_b, mask_b = renderer(Vb, seed=4, background=(1.0, 1.0, 1.0))
    with torch.no_grad():
        renderer(V0 * 0.5, seed=9)
    (loss(rgb_a2, mask_a2) + loss(rgb_b, mask_b)).backward()

    assert torch.equal(rgb_a, rgb_a2) and torch.equal(mask_a, mask_a2)
    torch.testing.assert_close(Va2.grad, Va.grad, rtol=1e-5, atol=1e-4)
    assert Vb.grad.abs().sum() > 0
    other, _ = renderer(V0, seed=4, background=BLUE, need_mask=False)
    assert not torch.equal(other, rgb_a)  # the seed does change the samples


def test_twin_renders_what_the_renderer_does_and_held_positions_still_take_a_new_background(square_renderer):
    """Renderer.twin() gives the same images for the same positions and seed. A render without gradients
    of the positions a scene already holds leaves its vertices alone (no rebuild) but still shows the new
    background, and renders of other positions (with or without gradients, image or mask) in between are
    never mistaken for them."""
    mesh, renderer = square_renderer
    V0 = torch.tensor(mesh.V, dtype=torch.float32)
    V1 = V0 * 1.15
    twin = renderer.twin()
    assert (twin.resolution, twin.spp, twin.look, twin.views) == (renderer.resolution, renderer.spp, renderer.look,
                                                                 renderer.views)
    with torch.no_grad():
        blue, _ = twin(V0, seed=5, background=BLUE, need_mask=False)
        white, _ = twin(V0, seed=5, background=(1.0, 1.0, 1.0), need_mask=False)  # positions held: skipped
        ref_blue, ref_mask = renderer(V0, seed=5, background=BLUE)
        ref_white, _ = renderer(V0, seed=5, background=(1.0, 1.0, 1.0), need_mask=False)
    torch.testing.assert_close(blue, ref_blue, rtol=0, atol=1e-6)
    torch.testing.assert_close(white, ref_white, rtol=0, atol=1e-6)
    assert (white - blue).abs().max() > 0.5  # the background did change (negative control)

    # other positions in between, with gradients and without, then V0 again: V0's images and mask
    V = V1.clone().requires_grad_()
    rgb1, _ = twin(V, seed=5, background=BLUE)
    rgb1.sum().backward()
    with torch.no_grad():
        again, _ = twin(V0, seed=5, background=BLUE, need_mask=False)
        twin(V1, seed=5, background=BLUE, need_mask=False)  # the image scene moves, the mask scene keeps V1's
        _, mask0 = twin(V0, seed=5, background=BLUE)
    torch.testing.assert_close(again, ref_blue, rtol=0, atol=1e-6)
    torch.testing.assert_close(mask0, ref_mask, rtol=0, atol=1e-6)
    assert (rgb1.detach() - ref_blue).abs().max() > 0.1  # V1 does look different


def test_no_kernel_recompilation_across_iterations():
    """After one pass over the views, iterations with new positions, seeds and background colours
    launch only kernels Dr.Jit already holds in memory."""
    import drjit as dr

    mesh = textured_cube(0.6)
    renderer = Renderer(mesh, "3d", resolution=RES, spp=SPP)
    V0 = torch.tensor(mesh.V)
    rng = np.random.default_rng(0)
    history = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        new_kernels = []
        for it in range(2 * renderer.num_views):
            dr.kernel_history_clear()
            V = (V0 + 0.02 * torch.tensor(rng.normal(size=V0.shape))).requires_grad_()
            rgb, mask = renderer(V, view=it % renderer.num_views, seed=it, background=tuple(rng.random(3)))
            ((rgb * RAMP_RGB).sum() + mask.sum()).backward()
            kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
            # compiled now, or loaded from the on-disk cache: either way not reused from memory
            new_kernels.append(sum(1 for k in kernels if not k["cache_hit"] or k["cache_disk"]))
            assert len(kernels) > 0
    finally:
        dr.kernel_history_clear()
        dr.set_flag(dr.JitFlag.KernelHistory, history)
    assert new_kernels[renderer.num_views:] == [0] * renderer.num_views, new_kernels


def test_shaded_look_is_differentiable_and_composited():
    """Shaded cube over a green background: the composite is exact where the mesh is not, the lit
    red faces stay red after the sRGB encoding, and the gradient is finite."""
    mesh = cube((0.0, 0.0, 0.0), 0.6, (0.8, 0.3, 0.2))
    renderer = Renderer(mesh, "3d", resolution=RES, spp=SPP, look="shaded")
    V = torch.tensor(mesh.V, requires_grad=True)
    rgb, mask = renderer(V, view=0, seed=0, background=(0.0, 1.0, 0.0))
    assert rgb.shape == (RES, RES, 3) and mask.shape == (RES, RES)
    assert torch.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
    np.testing.assert_allclose(rgb[0, 0].detach().numpy(), [0.0, 1.0, 0.0], atol=1e-6)  # background corner
    centre = rgb[RES // 2, RES // 2].detach().numpy()
    assert centre[0] > centre[1] and centre[0] > centre[2]  # the red cube, lit
    ((rgb * RAMP_RGB).sum() + mask.sum()).backward()
    assert torch.isfinite(V.grad).all() and V.grad.abs().sum() > 0


# ------------------------------------------------------------------------------------------------
# Conventions


def test_texture_top_row_shows_at_the_top():
    """OBJ UVs (v up) with a texture whose top half is red: the top of the image is red, in the
    differentiable renderer and in the scene templates."""
    texture = np.zeros((64, 64, 3), dtype=np.float32)
    texture[:32, :, 0] = 1.0  # top rows red
    texture[32:, :, 2] = 1.0  # bottom rows blue
    mesh = square(texture)
    renderer = Renderer(mesh, "2d", resolution=RES, spp=SPP)
    c = 0.5 * (mesh.V.min(axis=0) + mesh.V.max(axis=0))
    V = (mesh.V - c) * np.array([1.2 / 0.5, 1.2 / 0.7, 1.0])  # fills the frame
    with torch.no_grad():
        rgb, _ = renderer(torch.tensor(V), need_mask=False)
    top, bottom = rgb[: RES // 4].mean(dim=(0, 1)), rgb[-RES // 4:].mean(dim=(0, 1))
    assert top[0] > 0.95 and top[2] < 0.05
    assert bottom[2] > 0.95 and bottom[0] < 0.05

    scene = load_scene("2d", mesh=mesh.with_vertices(V), spp=4, width=16, height=16)
    (image,) = render_template_views(scene)
    assert image[:4, :, 0].mean() > 0.9 and image[:4, :, 2].mean() < 0.1
    assert image[-4:, :, 2].mean() > 0.9 and image[-4:, :, 0].mean() < 0.1


def test_projection_matches_rendered_positions_in_every_3d_view():
    """A small cube off the origin: in each view of the '3d' rig the centroid of its rendered mask is
    where ``project`` puts its centre (x right, y down), and it shows its vertex colour."""
    center = np.array([0.22, 0.17, -0.12])
    mesh = cube(center, 0.15, (0.1, 0.9, 0.3))
    renderer = Renderer(mesh, "3d", resolution=RES, spp=SPP)
    assert renderer.num_views == 4 and renderer.views == rig_views("3d")
    ys, xs = np.mgrid[0:RES, 0:RES] + 0.5
    for view in range(renderer.num_views):
        with torch.no_grad():
            rgb, mask = renderer(torch.tensor(mesh.V), view=view)
        m = mask.numpy()
        assert m.sum() > 4
        centroid = np.array([(xs * m).sum(), (ys * m).sum()]) / m.sum()
        np.testing.assert_allclose(centroid, renderer.project(center[None], view)[0], atol=0.5)
        inside = m > 0.99
        np.testing.assert_allclose(rgb.numpy()[inside].mean(axis=0), [0.1, 0.9, 0.3], atol=0.02)


def test_planar_mesh_faces_the_camera_whatever_its_winding(square_renderer):
    """Area emitters are one-sided: a 2D mesh given clockwise is turned to face +z, not rendered black."""
    mesh, renderer = square_renderer
    flipped = Mesh(V=mesh.V, F=mesh.F[:, ::-1].copy(), TC=mesh.TC, FTC=mesh.FTC[:, ::-1].copy(), texture=mesh.texture)
    other = Renderer(flipped, "2d", resolution=RES, spp=SPP)
    with torch.no_grad():
        a, _ = renderer(torch.tensor(mesh.V), seed=1, need_mask=False)
        b, _ = other(torch.tensor(mesh.V), seed=1, need_mask=False)
    assert a.mean() > 0.1
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_annotate_draws_handles_anchors_and_arrow(square_renderer):
    mesh, renderer = square_renderer
    image = np.ones((RES * 4, RES * 4, 3), dtype=np.float32)  # a 4x larger picture of the same view
    handle, target, anchor = np.array([[0.2, 0.2, 0.0]]), np.array([[-0.2, 0.2, 0.0]]), np.array([[0.0, -0.3, 0.0]])
    out = annotate(image, renderer, 0, handle, target, anchor)
    assert out.shape == image.shape and out.dtype == np.float32

    def pixel(p):
        x, y = renderer.project(p, 0)[0] * 4
        return out[int(y), int(x)]

    np.testing.assert_allclose(pixel(handle), np.array([230, 30, 30]) / 255, atol=1e-6)
    np.testing.assert_allclose(pixel(anchor), np.array([30, 180, 60]) / 255, atol=1e-6)
    np.testing.assert_allclose(pixel(0.5 * (handle + target)), [128 / 255] * 3, atol=1e-6)
    assert pixel(np.array([[0.0, -0.1, 0.0]])).min() == 1.0  # elsewhere untouched


# ------------------------------------------------------------------------------------------------
# Templates and the command


@pytest.mark.parametrize("template", sorted(p.name for p in SCENES_DIR.glob("*.xml")))
def test_every_template_loads_and_renders(template):
    mesh = cube((0.0, 0.0, 0.0), 0.5, (0.9, 0.6, 0.1))
    scene = load_scene(SCENES_DIR / template, mesh=mesh, spp=4, width=16, height=16)
    images = render_template_views(scene)
    assert len(images) == len(scene.sensors()) >= 1
    for image in images:
        assert image.shape == (16, 16, 3) and np.isfinite(image).all()
        # the mesh is in the middle of every view and differs from the corner (background or ground)
        assert np.abs(image[8, 8] - image[0, 0]).max() > 0.05


def test_load_scene_rejects_unknown_parameters():
    with pytest.raises(ValueError, match="no parameter"):
        load_scene("2d", spp=4, widht=16)


def test_render_command_writes_png_and_exr(tmp_path):
    import OpenEXR
    from PIL import Image

    from apap_mi.cli import main

    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    octahedron = Mesh(V=V, F=F, colors=np.tile(np.float32([0.9, 0.6, 0.1]), (6, 1)))
    obj = save_obj(octahedron, tmp_path / "octahedron.obj")
    png, exr = tmp_path / "out" / "strip.png", tmp_path / "out" / "strip.exr"
    assert main(["render", str(obj), "--views", "4", "--spp", "4", "--resolution", "16",
                 "--out", str(png), "--out", str(exr)]) == 0
    strip = np.asarray(Image.open(png))
    assert strip.shape == (16, 64, 3)
    with OpenEXR.File(str(exr)) as f:
        linear = f.channels()["RGB"].pixels
    assert linear.shape == (16, 64, 3) and linear.dtype == np.float32
    # PNG = sRGB encoding of the EXR's linear values
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.clip(linear, 0, 1) ** (1 / 2.4) - 0.055)
    np.testing.assert_allclose(strip / 255.0, np.clip(srgb, 0, 1), atol=1 / 255 + 1e-6)
    assert strip[8, 8].tolist() != strip[0, 0].tolist()  # the mesh shows in the first view


# ------------------------------------------------------------------------------------------------
# sRGB transfer function

SRGB_POINTS = [(0.0, 0.0), (1.0, 1.0), (0.0031308, 0.0404500), (0.18, 0.4613561), (0.5, 0.7353570),
               (0.2140411, 0.5), (0.0010, 0.01292)]
"""(linear, encoded) pairs of IEC 61966-2-1 (to 7 digits): the ends, the break point, 18% grey, linear 0.5,
encoded 0.5 and a point on the straight segment."""


def test_srgb_matches_the_standard_at_known_points_for_numpy_and_torch():
    from apap_mi.render.srgb import linear_to_srgb, srgb_to_linear

    lin, enc = (np.array(c) for c in zip(*SRGB_POINTS))
    np.testing.assert_allclose(linear_to_srgb(lin), enc, atol=1e-7)
    np.testing.assert_allclose(srgb_to_linear(enc), lin, atol=1e-7)
    for dtype in (torch.float32, torch.float64):
        out = linear_to_srgb(torch.tensor(lin, dtype=dtype))
        assert isinstance(out, torch.Tensor) and out.dtype == dtype
        np.testing.assert_allclose(out.numpy(), enc, atol=1e-6 if dtype == torch.float32 else 1e-7)
        np.testing.assert_allclose(srgb_to_linear(torch.tensor(enc, dtype=dtype)).numpy(), lin, atol=1e-6)
    x = np.linspace(-0.5, 1.5, 2001)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), np.clip(x, 0, 1), atol=1e-12)  # inverse on [0, 1]
    # one formula for both kinds: float64 results agree up to the last bits of each library's pow
    np.testing.assert_allclose(linear_to_srgb(torch.tensor(x)).numpy(), linear_to_srgb(x), rtol=1e-14, atol=0)


def test_srgb_gradient_is_finite_and_the_module_loads_without_torch():
    import subprocess
    import sys

    from apap_mi.render.srgb import linear_to_srgb

    x = torch.tensor([0.0, 0.001, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(linear_to_srgb(x).sum(), x)
    assert torch.isfinite(g).all()
    assert g[0] == g[1] == 12.92  # the straight segment
    np.testing.assert_allclose(g[2].item(), 1.055 / 2.4 * 0.5 ** (1 / 2.4 - 1), rtol=1e-12)
    code = "import sys, apap_mi.render.srgb as s; s.linear_to_srgb([0.5]); assert 'torch' not in sys.modules, 'torch loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------------
# Input checks


def test_inputs_are_checked_with_helpful_messages(square_renderer):
    mesh, renderer = square_renderer
    with pytest.raises(ValueError, match=r"shape \(25, 3\)"):
        renderer(torch.zeros(3, 3))
    with pytest.raises(IndexError, match="1 views"):
        renderer(torch.tensor(mesh.V), view=1)
    with pytest.raises(ValueError, match="background"):
        renderer(torch.tensor(mesh.V), background=(1.0, 0.0))
    with pytest.raises(ValueError, match="look"):
        Renderer(mesh, "2d", look="toon")
    with pytest.raises(ValueError, match="reparameterised"):
        Renderer(mesh, "2d", integrator="prb_reparam")
    with pytest.raises(ValueError, match="rig"):
        Renderer(mesh, "4d")
    with pytest.raises(ValueError, match="y axis"):
        rig_views([(0.0, 2.0, 0.0)])


def test_the_far_2d_rig_frames_the_unit_square_in_the_middle_two_thirds():
    """Rig '2d' sees exactly [-0.5, 0.5]^2 of z = 0 (a normalised 2D mesh touches the frame); '2d_far', the same
    camera at 1.5, shows it in the middle two thirds, so a mesh an edit makes 1.5 times as wide stays in view."""
    from apap_mi.render.cameras import RIGS, project

    corners = np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 0.0]])
    near = project(corners, RIGS["2d"][0], 96, 96)
    far = project(corners, RIGS["2d_far"][0], 96, 96)
    np.testing.assert_allclose(np.sort(near[:, 0]), [0.0, 96.0], atol=0.05)
    np.testing.assert_allclose(np.sort(far[:, 0]), [16.0, 80.0], atol=0.05)
    np.testing.assert_allclose(np.sort(project(1.5 * corners, RIGS["2d_far"][0], 96, 96)[:, 0]), [0.0, 96.0], atol=0.05)
