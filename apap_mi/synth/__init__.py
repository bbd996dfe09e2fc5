"""APAP-Synth: procedural object families whose plausible edits are known.

Each family (:class:`~apap_mi.synth.family.Family`) has typed parameters θ with plausible ranges,
``sample(seed)``, ``build(θ)`` (one connected watertight manifold mesh with part colours, normalised
to the unit cube) and ``edits(θ)`` (one-parameter changes θ -> θ' whose plausible answer is build(θ')).
:func:`make_edit` turns one into handles, anchors and the intended target shape, in 3D or as a 2D
side view::

    from apap_mi.synth import CATEGORIES, family, make_edit
    fam = family("table")
    theta = fam.sample(0)
    mesh = fam.build(theta)                     # ~6k vertices, remeshed for deformation
    quick = fam.build(theta, remesh=False)      # the exact union in milliseconds (renders, samples)
    edit = make_edit("table", 0, fam.edits(theta)[0][0], dim="2d")
    edit.source, edit.target, edit.to_edit()    # 2D mesh, intended shape, apap_mi.edit.Edit

The benchmark's seed splits and its list of edits are in :mod:`apap_mi.synth.benchmark`. The
articulated families (:data:`ARTICULATED`: a toy quadruped) have edits that turn parts about joints,
whose handles carry the rotation (:class:`Turn`); they are not benchmark categories.

Objects are built in metres standing on y = 0; their side view (the 2D rig: camera on +z, +y up)
shows the profile that the family's edits change.
"""

from apap_mi.synth.family import EditSpec, Family, Turn, as_dict, param, ranges, shape_fields
from apap_mi.synth.primitives import BuildError, Part
from apap_mi.synth.catalog import ARTICULATED, ARTICULATED_CATEGORIES, CATEGORIES, FAMILIES, family
from apap_mi.synth.edits import (
    REGION_RADIUS, SynthEdit, edit_names, make_combined_edit, make_edit, make_edits, planar_edit)
from apap_mi.synth.planar import PlanarConfig, PlanarView, planar_from_mesh
from apap_mi.synth.benchmark import (
    BENCHMARK_SEEDS, REFERENCE_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS, BenchmarkEdit, benchmark_edits)

__all__ = [
    "ARTICULATED", "ARTICULATED_CATEGORIES", "BENCHMARK_SEEDS", "BenchmarkEdit", "BuildError", "CATEGORIES",
    "EditSpec", "FAMILIES", "Family", "Part", "PlanarConfig", "PlanarView", "REFERENCE_SEEDS", "REGION_RADIUS",
    "SynthEdit", "TRAIN_SEEDS", "Turn", "VALIDATION_SEEDS", "as_dict", "benchmark_edits", "edit_names", "family",
    "make_combined_edit", "make_edit", "make_edits", "param", "planar_edit", "planar_from_mesh", "ranges",
    "shape_fields",
]
