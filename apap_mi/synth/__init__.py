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

Objects are built in metres standing on y = 0; their side view (the 2D rig: camera on +z, +y up)
shows the profile that the family's edits change.
"""

from apap_mi.synth.family import EditSpec, Family, as_dict, param, ranges, shape_fields, unit_frame
from apap_mi.synth.furniture import BOOKSHELF, CHAIR, SOFA, STOOL, TABLE
from apap_mi.synth.household import BOTTLE, FLOOR_LAMP, MUG, VASE
from apap_mi.synth.primitives import BuildError, Part
from apap_mi.synth.edits import REGION_RADIUS, SynthEdit, edit_names, make_edit, make_edits, planar_edit
from apap_mi.synth.planar import PlanarConfig, PlanarView, planar_from_mesh

FAMILIES: tuple[Family, ...] = (TABLE, CHAIR, STOOL, FLOOR_LAMP, MUG, BOTTLE, BOOKSHELF, SOFA, VASE)
CATEGORIES: tuple[str, ...] = tuple(f.name for f in FAMILIES)


def family(name: str) -> Family:
    """The family of category ``name`` (one of :data:`CATEGORIES`)."""
    for f in FAMILIES:
        if f.name == name:
            return f
    raise KeyError(f"unknown category '{name}'; choose one of {', '.join(CATEGORIES)}")


__all__ = [
    "BuildError", "CATEGORIES", "EditSpec", "FAMILIES", "Family", "Part", "PlanarConfig", "PlanarView",
    "REGION_RADIUS", "SynthEdit", "as_dict", "edit_names", "family", "make_edit", "make_edits", "param", "planar_edit",
    "planar_from_mesh", "ranges", "shape_fields", "unit_frame",
]
