"""Meshes, differential operators and the differentiable Poisson solve (paper Sec. 3.1).

Names are imported on first use (PEP 562): reading a mesh does not load torch.
"""

from importlib import import_module

_WHERE = {
    **dict.fromkeys(["DEFAULT_COLOR", "Mesh", "MeshError", "Normalization", "clean", "double_areas",
                     "drop_small_components", "face_components", "load_mesh", "normalize", "save_obj", "unit_box"],
                    "mesh"),
    **dict.fromkeys(["flatten_jacobians", "grad", "jacobians", "laplacian", "mass", "unflatten_jacobians"], "operators"),
    **dict.fromkeys(["PoissonSystem", "check_anchored_components"], "poisson"),
    **dict.fromkeys(["HeatGeodesics", "heat_geodesic_distance"], "geodesic"),
}

__all__ = list(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f"apap_mi.geometry.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'apap_mi.geometry' has no attribute {name!r}")
