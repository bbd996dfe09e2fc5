"""Differentiable rendering (the R of Alg. 1), camera rigs, markers for pictures, scene templates and sRGB.

    from apap_mi.render import Renderer, rig_views
    R = Renderer(mesh, "3d", resolution=256, spp=4)
    rgb, mask = R(V, view=i, seed=it, background=torch.rand(3))   # both differentiable w.r.t. V

Names are imported on first use (PEP 562): ``apap_mi.render.srgb`` and the cameras load neither torch
nor Mitsuba.
"""

from importlib import import_module

_WHERE = {
    **dict.fromkeys(["FOV_X_DEG", "RIGS", "camera_frame", "project", "rig_views", "turntable_views"], "cameras"),
    "annotate": "markers",
    **dict.fromkeys(["DEFAULT_INTEGRATOR", "LOOKS", "Renderer"], "renderer"),
    **dict.fromkeys(["SCENES_DIR", "load_scene", "render_template_views", "template_path"], "scenes"),
    **dict.fromkeys(["linear_to_srgb", "srgb_to_linear"], "srgb"),
}

__all__ = list(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f"apap_mi.render.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'apap_mi.render' has no attribute {name!r}")
