"""The differentiable renderer R of Alg. 1: Mitsuba 3 scenes driven from torch through ``dr.wrap``.

    rgb, mask = R(V)          V: (V, 3) torch vertex positions of the mesh

Gradients reach ``V`` from the interior of the image (texture moving with the surface) and from its
outline (visibility), so boundary vertices move when the prior wants the silhouette to change.
How the scenes are set up, and why (Mitsuba 3.9 / Dr.Jit 1.5):

- Only the projective integrators (``prb_projective``, ``direct_projective``) differentiate
  visibility; ``direct``/``prb`` give interior gradients only. ``sppi=0`` switches off indirect
  (shadow) silhouettes, whose guiding structure would re-JIT kernels every iteration.
- The unlit image is the emission at the first hit. ``direct_projective`` with its ``max_depth``
  set to 1 computes exactly that (its light and BSDF samples are masked off) in one AD pass;
  ``prb_projective`` with ``max_depth=1`` gives identical gradients but replays the path for
  radiative backpropagation, which costs more per iteration; ``direct_projective`` is the default
  (timings per integrator and resolution: ``experiments/results/bench_render.json``).
- The film's reconstruction filter is a box: with ``sample_border=True`` (needed for meshes that
  touch the frame) Gaussian and tent filters overestimate silhouette gradients; with the box they
  match finite differences and the analytic value (``tests/test_render.py``). Anti-aliasing comes
  from the spp.
- Texcoords live per face corner (``corner_uv_texture``), so vertices are never split along UV
  seams: split vertices make every seam edge an open boundary that the integrator treats as outline.
- Area emitters emit on their front side only (the side the shading normal faces), so an open or
  inconsistently oriented mesh seen from behind would show black, which the prior then tries to
  "fix"; near an outline a smooth shading normal may even face away on a front face. Both sides
  show their colour, as nvdiffrast draws them: the integrator is ``direct_projective`` with the
  first hit's incident direction mirrored to the front of the shading frame before the emitter is
  evaluated (:func:`two_sided_emission`). Its boundary term already evaluates the foreground from
  the front (``si_fg.wi = (0, 0, 1)`` in ``sample_radiance_difference``), so interior and outline
  now agree; with one-sided emission an open boundary seen from behind got the outline term of a
  front face (AD off by a whole colour step against finite differences, ``tests/test_render.py``).
- Film alpha has no gradient w.r.t. vertices, so the coverage mask is a second scene rendered inside
  the same wrapped call, from the same positions: the mesh without emission in front of a uniform
  environment of radiance 1, mask = 1 - image. A surface blocks the environment from either side,
  so the mask is two-sided in one render.
- The background of the unlit look is a ``constant`` emitter whose radiance is set before each
  render: no recompilation, and the silhouette gradient sees the true background colour.
- Vertex normals are kept (smooth shading frames): with flat shading the projective integrators
  give wrong vertex gradients.

``mi.set_variant`` is process-wide state owned by Mitsuba: the constructor sets ``variant`` and
each call sets it again if another part of the program changed it in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

import apap_mi  # noqa: F401  (selects libLLVM before drjit is imported)
from apap_mi._llvm import require_libllvm
from apap_mi.geometry.mesh import Mesh
from apap_mi.options import LOOKS
from apap_mi.render.cameras import FOV_X_DEG, Views, project, rig_views
from apap_mi.render.srgb import linear_to_srgb, srgb_to_linear

PROJECTIVE_INTEGRATORS = ("prb_projective", "direct_projective")
PLAIN_INTEGRATORS = ("direct", "prb")  # interior gradients only (no silhouettes): for comparisons
DEFAULT_INTEGRATOR = "direct_projective"

# Lighting of the 'shaded' look: a dim uniform environment and a key light from above and in front,
# in linear radiance units (the image is sRGB-encoded afterwards).
SHADED_ENV_RADIANCE = 0.25
SHADED_KEY_IRRADIANCE = 2.5
SHADED_KEY_DIRECTION = (-0.35, -1.0, -0.55)  # direction the light travels


# ----------------------------------------------------------------------------------------------
# Mesh preparation (numpy, no Mitsuba)


def orient_faces(V: np.ndarray, F: np.ndarray, planar: bool) -> np.ndarray:
    """(F, 3) faces whose front side faces the cameras, for one-sided emitters.

    An area emitter only emits on the side its normal points to. A planar mesh (z = 0) is seen from
    +z, so every face is turned to have n_z >= 0; a 3D mesh is turned inside out when its signed
    volume is negative (outward orientation for a closed, consistently oriented mesh). The renderer
    shows the other side too (:func:`two_sided_emission`); the scene templates show this one.
    """
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    if planar:
        flip = n[:, 2] < 0
    else:
        volume = np.einsum("ij,ij->", V[F[:, 0]], n) / 6.0
        flip = np.full(len(F), volume < 0)
    out = F.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


@dataclass
class _Geometry:
    """The mesh as Mitsuba sees it: the mesh's own vertices (never split), faces turned to face the
    cameras, and either per-corner texcoords or vertex colours."""

    F: np.ndarray  # (F, 3) into the mesh's V
    corner_uv: np.ndarray | None  # (F, 3, 2) texcoords of each face corner, Mitsuba's v (down)
    colors: np.ndarray | None  # (V, 3) display values, used when there is no texture


def mesh_geometry(mesh: Mesh) -> _Geometry:
    F = orient_faces(mesh.V, mesh.F, mesh.is_planar)
    if mesh.has_texture:
        flip = np.any(F != mesh.F, axis=1)
        FTC = mesh.FTC.copy()
        FTC[flip] = FTC[flip][:, [0, 2, 1]]
        corner_uv = mesh.TC[FTC].copy()
        # OBJ's v grows upwards from the bottom row; Mitsuba's bitmap lookup has v = 0 at row 0 (top)
        corner_uv[..., 1] = 1.0 - corner_uv[..., 1]
        return _Geometry(F=F, corner_uv=corner_uv, colors=None)
    return _Geometry(F=F, corner_uv=None, colors=mesh.vertex_colors())


def corner_uv_texture(mi, bitmap):
    """A Mitsuba texture that looks ``bitmap`` up at per-corner texcoords stored as face attributes.

    Mitsuba meshes hold one texcoord per vertex, so the usual way in is to split vertices along UV
    seams. The projective integrators then see every seam edge as an open boundary, i.e. a silhouette,
    which adds noise and bias to the silhouette gradient (Mitsuba issue 1648). Instead the mesh keeps
    its vertices and carries ``face_uva = (u0, v0, u1)``, ``face_uvb = (v1, u2, v2)``; without vertex
    texcoords Mitsuba sets ``si.uv`` to the barycentric coordinates (b1, b2), which are differentiable
    w.r.t. the vertices, so

        uv = b0 uv_0 + b1 uv_1 + b2 uv_2.

    The class derives from the current variant's ``mi.Texture``, hence it is defined here.
    ``is_spatially_varying`` is False so that area emitters do not try to importance-sample it in a
    UV parameterisation the mesh does not have; evaluation is still per point.
    """

    class CornerUVTexture(mi.Texture):
        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.bitmap = bitmap

        def eval(self, si, active=True):
            a = si.shape.eval_attribute_3("face_uva", si, active)
            b = si.shape.eval_attribute_3("face_uvb", si, active)
            b1, b2 = si.uv.x, si.uv.y
            b0 = 1.0 - b1 - b2
            si_tex = mi.SurfaceInteraction3f(si)
            si_tex.uv = mi.Point2f(b0 * a.x + b1 * a.z + b2 * b.y, b0 * a.y + b1 * b.x + b2 * b.z)
            return self.bitmap.eval(si_tex, active)

        def eval_3(self, si, active=True):
            return self.eval(si, active)

        def mean(self):
            return self.bitmap.mean()

        def is_spatially_varying(self):
            return False

        def traverse(self, callback):
            pass  # the texture is fixed: nothing to optimise or update

        def to_string(self):
            return "CornerUVTexture[]"

    return CornerUVTexture(mi.Properties())


def two_sided_emission(mi, dr, base):
    """A subclass of the projective integrator class ``base`` whose first hit shows an area emitter
    from either side.

    Before the parent's ``sample`` evaluates the emission, the incident direction of the primary hit
    is mirrored into the upper hemisphere of the shading frame, wi = (wi_x, wi_y, |wi_z|): the area
    emitter's one-sided test cos(theta_i) > 0 then always passes, and nothing else of the hit changes
    (position, UV, attributes, their derivatives). The hit is traced as the parent traces it, with
    gradients in the differentiable phases, and handed in as ``si_shade`` (the parent's own hook for
    a given first interaction). Meant for max_depth 1 (emission only); defined per variant, since
    ``base`` is the current variant's class.
    """

    class TwoSidedEmission(base):
        def sample(self, mode, scene, sampler, ray, depth, δL, state_in, active, project=False, si_shade=None,
                   **kwargs):
            if si_shade is None:
                with dr.resume_grad(when=mode != dr.ADMode.Primal):
                    si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
                    si.wi = mi.Vector3f(si.wi.x, si.wi.y, dr.abs(si.wi.z))
                si_shade = si
            return super().sample(mode, scene, sampler, ray, depth, δL, state_in, active, project, si_shade, **kwargs)

        def to_string(self):
            return f"TwoSidedEmission[{base.__name__}]"

    return TwoSidedEmission


# ----------------------------------------------------------------------------------------------
# The renderer


@dataclass
class _CallState:
    """What one differentiable call set in the scenes, so the backward pass can restore it."""

    view: int
    seed: int
    background: tuple[float, float, float]
    render_mask: bool
    positions: object = None  # the AD-attached mi.Float of that call


class Renderer:
    """Differentiable renders of one mesh from a fixed set of cameras.

    Args:
        mesh: the source mesh; its faces, UVs/texture or vertex colours are fixed, positions are
            given at each call.
        views: camera positions [(x, y, z), ...] or a rig name: '2d' (one camera at (0, 0, 1)) or
            '3d' (front, right, left, back at radius 1.5). All look at the origin, +y up, with a
            horizontal field of view of 53.14 degrees.
        resolution: image side in pixels (square images). The paper renders 512^2 for Stable
            Diffusion; the cost grows with the pixel count.
        spp: samples per pixel, box-filtered: the anti-aliasing (the official code supersamples
            its rasteriser instead). 4 is enough for SDS, whose noise dominates; the
            silhouette gradient's noise falls as 1/sqrt(spp).
        look: 'unlit' (the paper's: each pixel shows the texture or vertex colour, no shading) or
            'shaded' (diffuse BSDF with the texture as albedo, a uniform environment and a key
            light, sRGB-encoded).
        variant: Mitsuba variant; 'llvm_ad_rgb' for torch tensors on the CPU, 'cuda_ad_rgb' for
            tensors on a CUDA device. Set process-wide (``mi.set_variant``).
        integrator: 'direct_projective' (default: silhouette gradients in one AD pass),
            'prb_projective' (the same gradients, path replay), or 'direct'/'prb' (no silhouette
            gradients; for comparisons only).
        two_sided: the unlit look shows both sides of every face (see the module docstring); None:
            with 'direct_projective', the only integrator that supports it (the others are kept
            for comparisons and show one side). The shaded look is always two-sided (a
            ``twosided`` BSDF).
    """

    def __init__(self, mesh: Mesh, views: Views, resolution: int = 512, spp: int = 4, look: str = "unlit",
                 variant: str = "llvm_ad_rgb", integrator: str = DEFAULT_INTEGRATOR, two_sided: bool | None = None):
        if look not in LOOKS:
            raise ValueError(f"look must be one of {LOOKS}, got '{look}'")
        if integrator not in PROJECTIVE_INTEGRATORS + PLAIN_INTEGRATORS:
            raise ValueError(
                f"integrator must be one of {PROJECTIVE_INTEGRATORS + PLAIN_INTEGRATORS}, got '{integrator}' "
                "(the reparameterised integrators were removed in Mitsuba 3.5)")
        if int(resolution) < 1 or int(spp) < 1:
            raise ValueError(f"resolution and spp must be positive, got {resolution} and {spp}")
        if not variant.endswith("_ad_rgb"):
            raise ValueError(f"variant must be an AD RGB variant ('llvm_ad_rgb' or 'cuda_ad_rgb'), got '{variant}'")
        if variant.startswith("llvm"):
            require_libllvm()
        import drjit as dr
        import mitsuba as mi

        if variant not in mi.variants():
            raise ValueError(f"Mitsuba variant '{variant}' is not available here; available: {mi.variants()}")
        mi.set_variant(variant)
        self._mi, self._dr = mi, dr

        self.mesh = mesh
        self.views = rig_views(views)
        self.resolution = int(resolution)
        self.spp = int(spp)
        self.look = look
        self.variant = variant
        self.integrator = integrator
        self.fov_x_deg = FOV_X_DEG
        self._geometry = mesh_geometry(mesh)
        self._python_objects: list = []  # Python-defined Mitsuba objects the scenes refer to
        if two_sided is None:
            two_sided = integrator == "direct_projective"
        if two_sided and integrator != "direct_projective" and look == "unlit":
            raise ValueError(f"two-sided unlit renders need the 'direct_projective' integrator, not '{integrator}'; "
                             "pass two_sided=False to compare with one-sided emitters")
        self.two_sided = bool(two_sided) or look == "shaded"

        self._scene = self._build_scene("image")
        self._params = mi.traverse(self._scene)
        self._mask_scene = self._build_scene("mask")
        self._mask_params = mi.traverse(self._mask_scene)
        self._state: _CallState | None = None  # state the scenes are in now
        self._pending: _CallState | None = None  # handed to the wrapped function
        # The positions each scene holds from a render without gradients (None: other or unknown ones).
        # Rendering the same positions again then leaves the vertices, and so the scene's acceleration
        # structure, as they are (see twin()).
        self._primal_vertices: dict[str, torch.Tensor | None] = {"image": None, "mask": None}

    # ------------------------------------------------------------------------------------------
    def twin(self) -> "Renderer":
        """Another renderer of the same mesh with the same settings and scenes of its own.

        Every change of the vertices rebuilds a scene's acceleration structure. A render of other
        positions between a render and its backward pass also costs two more rebuilds: the backward
        pass puts the scenes back first. So fixed positions rendered beside moving ones (the source
        beside the deformed mesh, for the delta denoising score) are rendered by a twin: it builds
        their structure once, and the same image follows from the same positions and seed."""
        return Renderer(self.mesh, views=self.views, resolution=self.resolution, spp=self.spp, look=self.look,
                        variant=self.variant, integrator=self.integrator, two_sided=self.two_sided)

    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def device(self) -> torch.device:
        """The torch device this variant exchanges tensors with."""
        return torch.device("cuda") if self.variant.startswith("cuda") else torch.device("cpu")

    def project(self, points: np.ndarray, view: int = 0) -> np.ndarray:
        """(N, 2) pixel coordinates (x right, y down) of world points (N, 3) in ``view``."""
        return project(points, self.views[self._check_view(view)], self.resolution, self.resolution, self.fov_x_deg)

    # ------------------------------------------------------------------------------------------
    def __call__(self, V: torch.Tensor, view: int = 0, seed: int = 0,
                 background: torch.Tensor | tuple | None = None,
                 need_mask: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Render ``view`` of the mesh with positions ``V``.

        Args:
            V: (V, 3) float32/float64 positions of the mesh's own vertices, on the device that
                matches the variant.
            view: index into ``views``.
            seed: Monte Carlo seed; use a new one every iteration. The same seed gives the same image.
            background: RGB colour (3,) shown where the mesh is not (black when None), in display
                values like the image. It is a constant: no gradient flows to it.
            need_mask: also return the coverage mask (costs a second render).
        Returns:
            rgb: (H, W, 3) float32 over ``background``; mask: (H, W) float32 coverage in [0, 1], or
            None without ``need_mask``. Both are differentiable w.r.t. ``V``, silhouettes included.
        """
        mi = self._mi
        view = self._check_view(view)
        V = self._check_vertices(V)
        bg = self._check_background(background)
        if mi.variant() != self.variant:
            mi.set_variant(self.variant)

        shaded = self.look == "shaded"
        # The shaded look renders over black and composites in torch, which needs the mask.
        render_mask = need_mask or (shaded and any(c != 0.0 for c in bg))
        scene_bg = (0.0, 0.0, 0.0) if shaded else bg
        Vs = V.to(torch.float32)

        if torch.is_grad_enabled() and V.requires_grad:
            state = _CallState(view=view, seed=int(seed), background=scene_bg, render_mask=render_mask)
            # Only tensors cross dr.wrap (it tries to differentiate every other argument too).
            self._pending = state
            # Wrapped per call rather than stored: a stored bound method would make a reference cycle
            # that keeps the scenes (and their Dr.Jit instances) alive until a garbage collection.
            out = self._dr.wrap(source="torch", target="drjit")(self._render_drjit)(Vs)
            rgb, mask = out if render_mask else (out, None)
            # mi.render's backward pass re-renders with whatever the scenes hold at that time; a call
            # made between this forward and its backward (another view, a picture) changed that.
            # The hooks run just before this call's backward node and put its state back.
            for t in (rgb, mask):
                if t is not None and t.requires_grad:
                    t.register_hook(self._restore_hook(state))
        else:
            rgb, mask = self._render_primal(Vs.detach(), view, int(seed), scene_bg, render_mask)

        if shaded:
            if mask is not None and any(c != 0.0 for c in bg):
                bg_lin = torch.as_tensor(srgb_to_linear(bg), dtype=rgb.dtype, device=rgb.device)
                rgb = rgb + (1.0 - mask)[..., None] * bg_lin
            rgb = linear_to_srgb(rgb)
        return rgb, (mask if need_mask else None)

    # ------------------------------------------------------------------------------------------
    # Dr.Jit side

    def _set_state(self, positions, background, render_mask: bool, plain: torch.Tensor | None = None) -> None:
        """Put ``positions`` into the image scene and, with ``render_mask``, into the mask scene, and the
        background into the image scene. ``plain``: the same positions as a torch tensor, for a render
        without gradients; a scene that already holds them keeps its vertices (no rebuild)."""
        mi = self._mi
        held = {k: plain is not None and v is not None and v.shape == plain.shape and bool(torch.equal(v, plain))
                for k, v in self._primal_vertices.items()}
        if not held["image"]:
            self._params["mesh.vertex_positions"] = positions
            self._primal_vertices["image"] = None if plain is None else plain.clone()
        if self.look == "unlit":
            self._params["bg.radiance.value"] = mi.Color3f(*background)
        self._params.update()
        if render_mask and not held["mask"]:  # else leave it: updating rebuilds its acceleration structure
            self._mask_params["mesh.vertex_positions"] = positions
            self._mask_params.update()
            self._primal_vertices["mask"] = None if plain is None else plain.clone()

    def _render_drjit(self, Vs):
        """Inside dr.wrap: ``Vs`` is an AD-attached (V, 3) mi.TensorXf; the rest is in ``_pending``."""
        mi, dr = self._mi, self._dr
        state, self._pending = self._pending, None
        view, seed = state.view, state.seed
        state.positions = dr.ravel(Vs)
        self._set_state(state.positions, state.background, state.render_mask)
        self._state = state
        rgb = mi.render(self._scene, self._params, sensor=view, spp=self.spp, seed=seed)
        if not state.render_mask:
            return rgb
        # Same seed: the mask's samples are the image's, so compositing does not add noise at edges.
        blocked = mi.render(self._mask_scene, self._mask_params, sensor=view, spp=self.spp, seed=seed)
        return rgb, 1.0 - blocked[:, :, 0]

    def _render_primal(self, Vs: torch.Tensor, view: int, seed: int, background, render_mask: bool):
        mi = self._mi
        positions = mi.Float(Vs.reshape(-1))
        self._set_state(positions, background, render_mask, plain=Vs)
        self._state = None
        rgb = mi.render(self._scene, sensor=view, spp=self.spp, seed=seed).torch()
        mask = None
        if render_mask:
            mask = 1.0 - mi.render(self._mask_scene, sensor=view, spp=self.spp, seed=seed).torch()[..., 0]
        return rgb.to(torch.float32), mask if mask is None else mask.to(torch.float32)

    def _restore_hook(self, state: _CallState):
        def hook(grad):
            if self._state is not state:
                self._set_state(state.positions, state.background, state.render_mask)
                self._state = state
            return grad

        return hook

    # ------------------------------------------------------------------------------------------
    # Scene construction

    def _build_scene(self, kind: str):
        """kind 'image': the mesh in its look (unlit: over the background emitter); 'mask': the mesh,
        emitting nothing, in front of a uniform environment of radiance 1."""
        mi = self._mi
        shape = self._mesh_shape(kind)
        emission_only = kind == "mask" or self.look == "unlit"
        scene: dict = {"type": "scene", "mesh": shape, "integrator": self._integrator_dict(kind, emission_only)}
        if kind == "image" and self.look == "unlit":
            scene["bg"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        if kind == "mask":
            scene["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
        if kind == "image" and self.look == "shaded":
            scene["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": SHADED_ENV_RADIANCE}}
            scene["key"] = {"type": "directional", "direction": list(SHADED_KEY_DIRECTION),
                            "irradiance": {"type": "rgb", "value": SHADED_KEY_IRRADIANCE}}
        for i, origin in enumerate(self.views):
            scene[f"view{i}"] = {
                "type": "perspective",
                "fov": self.fov_x_deg,
                "fov_axis": "x",
                "near_clip": 0.01,
                "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=[0, 0, 0], up=[0, 1, 0]),
                "film": {
                    "type": "hdrfilm", "width": self.resolution, "height": self.resolution,
                    "pixel_format": "rgb", "rfilter": {"type": "box"},  # see the module docstring
                    # projective integrators need it for shapes entering or leaving the frame
                    "sample_border": True,
                },
                "sampler": {"type": "independent", "sample_count": self.spp},
            }
        scene = mi.load_dict(scene)
        if self.integrator == "direct_projective" and emission_only:
            # direct_projective fixes max_depth to 2 in its constructor; at 1 its emitter and BSDF
            # samples are masked off and what is left is the emission at the first hit, i.e. the
            # unlit image, with the same silhouette and interior terms (see the module docstring).
            scene.integrator().max_depth = 1
        return scene

    def _integrator_dict(self, kind: str, emission_only: bool):
        if kind == "image" and self.look == "unlit" and self.two_sided:
            import drjit as dr

            mi = self._mi
            props = mi.Properties()
            props["sppi"] = 0  # as below
            base = type(mi.load_dict({"type": "direct_projective", "sppi": 0}))
            integrator = two_sided_emission(mi, dr, base)(props)
            self._python_objects.append(integrator)
            return integrator
        d: dict = {"type": self.integrator}
        if self.integrator in PROJECTIVE_INTEGRATORS:
            d["sppi"] = 0  # no indirect (shadow) silhouettes: see the module docstring
        if self.integrator in ("prb_projective", "prb"):
            d["max_depth"] = 1 if emission_only else 2  # emission only / direct lighting
        if not emission_only:
            d["hide_emitters"] = True  # the environment stays out of the picture: composited in torch
        return d

    def _mesh_shape(self, kind: str):
        mi = self._mi
        g = self._geometry
        F, corner_uv = g.F, g.corner_uv
        props = mi.Properties()
        black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        unlit = self.look == "unlit"
        if kind == "mask":
            # no emission; it only blocks the environment. Never sampled at max_depth 1.
            props["bsdf"] = mi.load_dict(black)
        elif corner_uv is not None:
            bitmap = mi.load_dict({
                "type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(self.mesh.texture, dtype=np.float32)),
                # unlit: the texture's values are the image; shaded: they are sRGB albedo
                "raw": unlit, "filter_type": "bilinear", "wrap_mode": "clamp"})
            albedo = corner_uv_texture(mi, bitmap)
            self._python_objects.append(albedo)
        else:
            albedo = {"type": "mesh_attribute", "name": "vertex_color"}
        if kind != "mask" and unlit:
            props["emitter"] = mi.load_dict({"type": "area", "radiance": albedo})
            # No reflection of the background emitter; with max_depth=1 this BSDF is never sampled.
            props["bsdf"] = mi.load_dict(black)
        elif kind != "mask":
            props["bsdf"] = mi.load_dict({"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": albedo}})
        shape = mi.Mesh("mesh", len(self.mesh.V), len(F), props, has_vertex_normals=True)
        if kind != "mask" and corner_uv is not None:
            uv = corner_uv.reshape(-1, 6).astype(np.float32)
            shape.add_attribute("face_uva", 3, mi.Float(np.ascontiguousarray(uv[:, :3]).reshape(-1)))
            shape.add_attribute("face_uvb", 3, mi.Float(np.ascontiguousarray(uv[:, 3:]).reshape(-1)))
        elif kind != "mask":
            colors = g.colors if unlit else srgb_to_linear(g.colors)
            shape.add_attribute("vertex_color", 3, mi.Float(np.asarray(colors, dtype=np.float32).reshape(-1)))
        p = mi.traverse(shape)
        p["vertex_positions"] = mi.Float(self.mesh.V.astype(np.float32).reshape(-1))
        p["faces"] = mi.UInt32(F.astype(np.uint32).reshape(-1))
        p.update()
        return shape

    # ------------------------------------------------------------------------------------------
    # Input checks

    def _check_view(self, view: int) -> int:
        view = int(view)
        if not 0 <= view < self.num_views:
            raise IndexError(f"view {view} out of range: this renderer has {self.num_views} views")
        return view

    def _check_vertices(self, V: torch.Tensor) -> torch.Tensor:
        if not isinstance(V, torch.Tensor):
            raise TypeError(f"V must be a torch.Tensor (V, 3), got {type(V).__name__}")
        n = len(self.mesh.V)
        if V.shape != (n, 3):
            raise ValueError(f"V must have shape ({n}, 3) (the mesh's own vertices), got {tuple(V.shape)}")
        if not V.dtype.is_floating_point:
            raise TypeError(f"V must be float32 or float64, got {V.dtype}")
        if V.device.type != self.device.type:
            raise ValueError(
                f"V is on {V.device} but variant '{self.variant}' exchanges tensors with {self.device.type}; "
                f"use variant={'cuda_ad_rgb' if V.device.type == 'cuda' else 'llvm_ad_rgb'} or move V")
        return V

    def _check_background(self, background) -> tuple[float, float, float]:
        if background is None:
            return (0.0, 0.0, 0.0)
        if isinstance(background, torch.Tensor):
            background = background.detach().reshape(-1).tolist()
        bg = tuple(float(c) for c in background)
        if len(bg) != 3 or not all(math.isfinite(c) for c in bg):
            raise ValueError(f"background must be 3 finite RGB values, got {background}")
        return bg
