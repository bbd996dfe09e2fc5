"""The APAP-Synth benchmark: disjoint seed splits and the list of edits a results table runs.

Family samples are drawn by seed (``family(category).sample(seed)``), and each use of them has its
own seeds, so the embedded prior never trains on a shape that its GIQA reference set or a benchmark
edit is drawn from, and settings are chosen on validation edits without looking at the benchmark's:

- :data:`TRAIN_SEEDS` (0 .. 9 999): renders that train the embedded prior (``apap-mi train-prior``);
- :data:`REFERENCE_SEEDS` (10 000 .. 10 999): its held-out loss and the k-NN GIQA reference renders;
- :data:`BENCHMARK_SEEDS` (20 000 .. 29 999): the edits of the results tables;
- :data:`VALIDATION_SEEDS` (30 000 .. 39 999): edits for choosing settings (the SDS strength study).

:func:`benchmark_edits` lists the edits of a table: round k takes seed ``first_seed + k`` of each
category in turn and its (k mod #edits)-th edit that shows in the dimension, so a longer list
extends a shorter one and every category and edit type comes up.
"""

from __future__ import annotations

from dataclasses import dataclass

from apap_mi.synth.catalog import CATEGORIES, family
from apap_mi.synth.edits import SynthEdit, edit_names, make_edit
from apap_mi.synth.planar import PlanarConfig

TRAIN_SEEDS = range(0, 10_000)
"""Seeds whose renders train the embedded prior."""
REFERENCE_SEEDS = range(10_000, 11_000)
"""Seeds of the reference set (the prior's held-out denoising loss, the GIQA reference renders)."""
BENCHMARK_SEEDS = range(20_000, 30_000)
"""Seeds of benchmark edits (a table of n edits uses about n / 9 of them, from the start)."""
VALIDATION_SEEDS = range(30_000, 40_000)
"""Seeds of validation edits, for choosing settings without looking at the benchmark."""
BENCHMARK_SEED_START = BENCHMARK_SEEDS.start
"""First seed of benchmark edits."""
VALIDATION_SEED_START = VALIDATION_SEEDS.start
"""First seed of validation edits."""


@dataclass(frozen=True)
class BenchmarkEdit:
    """One APAP-Synth edit of a table: edit ``edit_name`` of ``family(category).sample(seed)`` in ``dim``."""

    category: str
    seed: int
    edit_name: str
    dim: str

    @property
    def id(self) -> str:
        """Name of the edit in tables and run folders, e.g. ``2d_table_20000_taller``."""
        return f"{self.dim}_{self.category}_{self.seed}_{self.edit_name}"

    def build(self, planar: PlanarConfig = PlanarConfig()) -> SynthEdit:
        """The edit with its source and intended shape (``planar``: how a 2D mesh is made)."""
        return make_edit(self.category, self.seed, self.edit_name, self.dim, planar)


def benchmark_edits(dim: str, n: int, categories=None, first_seed: int = BENCHMARK_SEED_START) -> list[BenchmarkEdit]:
    """``n`` edits in ``dim`` ("2d" or "3d"): seeds first_seed, first_seed + 1, ..., categories in turn.

    Args:
        dim: "2d" (side views) or "3d".
        n: how many edits.
        categories: the families to draw from, in this order (default :data:`CATEGORIES`).
        first_seed: a seed of :data:`BENCHMARK_SEEDS` (default: its first) or :data:`VALIDATION_SEEDS`.
    """
    if first_seed not in BENCHMARK_SEEDS and first_seed not in VALIDATION_SEEDS:
        raise ValueError(
            f"edits use the benchmark seeds ({BENCHMARK_SEEDS.start}..{BENCHMARK_SEEDS.stop - 1}) or the validation "
            f"seeds ({VALIDATION_SEEDS.start}..{VALIDATION_SEEDS.stop - 1}); the seeds below are the prior's training "
            f"and reference seeds; got first_seed = {first_seed}")
    categories = list(categories or CATEGORIES)
    out: list[BenchmarkEdit] = []
    k = 0
    while len(out) < n:
        for c in categories:
            fam = family(c)
            names = edit_names(fam, fam.sample(first_seed + k), dim)
            if names and len(out) < n:
                out.append(BenchmarkEdit(c, first_seed + k, names[k % len(names)], dim))
        k += 1
        if k > 1000 and not out:
            raise ValueError(f"no edit of {categories} shows in {dim}")
    return out
