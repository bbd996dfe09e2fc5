"""Meshes, differential operators and the differentiable Poisson solve (paper Sec. 3.1)."""

from apap_mi.geometry.mesh import (
    DEFAULT_COLOR,
    Mesh,
    MeshError,
    Normalization,
    clean,
    double_areas,
    drop_small_components,
    face_components,
    load_mesh,
    normalize,
    save_obj,
)
from apap_mi.geometry.operators import flatten_jacobians, grad, jacobians, laplacian, mass
from apap_mi.geometry.poisson import PoissonSystem, check_anchored_components

__all__ = [
    "DEFAULT_COLOR", "Mesh", "MeshError", "Normalization", "PoissonSystem", "check_anchored_components",
    "clean", "double_areas", "drop_small_components", "face_components", "flatten_jacobians", "grad",
    "jacobians", "laplacian", "load_mesh", "mass", "normalize", "save_obj",
]
