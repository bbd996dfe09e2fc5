"""Differentiable rendering (the R of Alg. 1), camera rigs, markers for pictures and scene templates.

    from apap_mi.render import Renderer, rig_views
    R = Renderer(mesh, "3d", resolution=256, spp=4)
    rgb, mask = R(V, view=i, seed=it, background=torch.rand(3))   # both differentiable w.r.t. V
"""

from apap_mi.render.cameras import FOV_X_DEG, RIGS, camera_frame, project, rig_views, turntable_views
from apap_mi.render.markers import annotate
from apap_mi.render.renderer import DEFAULT_INTEGRATOR, LOOKS, Renderer
from apap_mi.render.scenes import SCENES_DIR, load_scene, render_template_views, template_path

__all__ = [
    "DEFAULT_INTEGRATOR", "FOV_X_DEG", "LOOKS", "RIGS", "Renderer", "SCENES_DIR", "annotate", "camera_frame",
    "load_scene", "project", "render_template_views", "rig_views", "template_path",
    "turntable_views",
]
