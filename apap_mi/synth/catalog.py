"""The APAP-Synth families by category name."""

from __future__ import annotations

from apap_mi.synth.animals import QUADRUPED
from apap_mi.synth.family import Family
from apap_mi.synth.furniture import BOOKSHELF, CHAIR, SOFA, STOOL, TABLE
from apap_mi.synth.household import BOTTLE, FLOOR_LAMP, MUG, VASE

FAMILIES: tuple[Family, ...] = (TABLE, CHAIR, STOOL, FLOOR_LAMP, MUG, BOTTLE, BOOKSHELF, SOFA, VASE)
CATEGORIES: tuple[str, ...] = tuple(f.name for f in FAMILIES)
"""The benchmark's categories (and the embedded prior's): edits that change a size."""

ARTICULATED: tuple[Family, ...] = (QUADRUPED,)
"""Families whose edits turn parts about joints (complex 3D deformations); not in the benchmark."""
ARTICULATED_CATEGORIES: tuple[str, ...] = tuple(f.name for f in ARTICULATED)


def family(name: str) -> Family:
    """The family of category ``name`` (one of :data:`CATEGORIES` or :data:`ARTICULATED_CATEGORIES`)."""
    for f in FAMILIES + ARTICULATED:
        if f.name == name:
            return f
    raise KeyError(f"unknown category '{name}'; choose one of {', '.join(CATEGORIES + ARTICULATED_CATEGORIES)}")
