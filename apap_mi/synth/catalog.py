"""The APAP-Synth families by category name."""

from __future__ import annotations

from apap_mi.synth.family import Family
from apap_mi.synth.furniture import BOOKSHELF, CHAIR, SOFA, STOOL, TABLE
from apap_mi.synth.household import BOTTLE, FLOOR_LAMP, MUG, VASE

FAMILIES: tuple[Family, ...] = (TABLE, CHAIR, STOOL, FLOOR_LAMP, MUG, BOTTLE, BOOKSHELF, SOFA, VASE)
CATEGORIES: tuple[str, ...] = tuple(f.name for f in FAMILIES)


def family(name: str) -> Family:
    """The family of category ``name`` (one of :data:`CATEGORIES`)."""
    for f in FAMILIES:
        if f.name == name:
            return f
    raise KeyError(f"unknown category '{name}'; choose one of {', '.join(CATEGORIES)}")
