"""Distance to a family: the distance to the closest member, minimised over the family's shape parameters θ.

Is the result still a table at all, whatever table? Both shapes are normalised to their own unit box
(:func:`~apap_mi.metrics.shapes.unit_box`), so the size does not count. A 3D mesh is compared with
the family's members by symmetric Chamfer distance. A planar mesh is compared with their side views:
the search minimises the Chamfer distance between the two REGIONS (area samples of the 2D mesh
against the projected front faces of the member, and back), which varies smoothly with θ where
1 - IoU of thin parts jumps pixel by pixel, and the distance reported is 1 - IoU of the silhouettes
at the θ found.

The minimum over the family is approached by bounded searches, each an upper bound: a coarse pass
over seeded family samples and the search's start, then Nelder-Mead in the unit box of the
continuous shape parameters from the best of them (integers and colours stay those of that start).
:func:`family_distance` runs one search per start and reports the best; the results tables start
them from θ and θ' of an APAP-Synth edit, as one started from θ alone often misses the intended
member θ' in 2D, where the objective is rugged (a taller table's top no longer overlaps the source's).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from apap_mi.metrics.shapes import as_arrays, point_surface_distance, sample_surface, silhouette_iou_distance, unit_box


@dataclass(frozen=True)
class FamilyFitConfig:
    """How :func:`family_distance` searches the family (the defaults are those of the results tables)."""

    n_candidates: int = 12
    """Family samples of the coarse pass of each search."""
    max_evals: int | None = None
    """Nelder-Mead evaluations of each search; None: 40 in 3D, 100 in 2D (2D members are cheaper to
    compare, and the thin parts of side views make their landscape rougher)."""
    n_samples: int = 1500
    """Surface samples per shape."""
    resolution: int = 1024
    """Resolution of the final silhouette comparison (2D)."""
    seed: int = 0
    """Seed of the surface samples and of the candidates (``seed * 1000 + k`` for candidate k)."""


@dataclass
class FamilyFit:
    """Result of :func:`family_distance`.

    Attributes:
        distance: the smallest distance found (Chamfer in 3D; in 2D, 1 - IoU of the silhouettes at the
            θ of smallest region Chamfer of a search, the smallest over the searches), both shapes in
            their own unit box.
        params: the family member that attains it.
        evaluations: how many shapes were built and compared.
        seconds: wall time.
    """

    distance: float
    params: object
    evaluations: int
    seconds: float


def _front_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces of a closed mesh facing the camera on +z: their projections tile its silhouette."""
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    n_z = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    return F[n_z > 1e-14]


class FamilyObjective:
    """Chamfer distance from one mesh to members of a family, each in its own unit box.

    Holds the mesh's surface samples and its AABB tree (built once; each member's is small) and counts
    the members it compares. ``planar`` meshes (z = 0) are compared with the members' side views.
    """

    def __init__(self, mesh, category: str, config: FamilyFitConfig):
        import igl

        from apap_mi.synth import family
        from apap_mi.synth.family import ranges, shape_fields

        self.family, self.config = family(category), config
        V, self.F = as_arrays(mesh)
        self.planar = bool(np.allclose(V[:, 2], 0.0))
        self.V = unit_box(V, self.planar)
        self.names = shape_fields(self.family.params_type)
        bounds = ranges(self.family.params_type)
        self.lo = np.array([bounds[k][0] for k in self.names])
        self.hi = np.array([bounds[k][1] for k in self.names])
        self.X = sample_surface(self.V, self.F, config.n_samples, config.seed)
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        self.evaluations = 0

    def member(self, params) -> tuple[np.ndarray, np.ndarray] | None:
        """(V, F) of build(θ) in the frame of comparison (unit cube, or side view in the unit square).

        None when θ does not build.
        """
        from apap_mi.synth.primitives import BuildError, union_arrays

        try:
            Vf, Ff = union_arrays(self.family.parts(params))
        except BuildError:
            return None
        Vf = unit_box(Vf, False)
        if self.planar:
            Vf, Ff = unit_box(Vf, True), _front_faces(Vf, Ff)
            Vf[:, 2] = 0.0
        return Vf, Ff

    def __call__(self, params) -> float:
        """Symmetric Chamfer distance between the mesh and build(θ) (inf if θ does not build)."""
        self.evaluations += 1
        m = self.member(params)
        if m is None:
            return np.inf
        Vf, Ff = m
        Y = sample_surface(Vf, Ff, self.config.n_samples, self.config.seed + 1)
        d_y = np.sqrt(self.tree.squared_distance(self.V, self.F, Y)[0])
        return 0.5 * float(point_surface_distance(self.X, Vf, Ff).mean() + d_y.mean())

    def with_u(self, base, u: np.ndarray):
        """θ of ``base`` with its shape parameters at ``u`` (K,) in their unit box."""
        x = self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)
        return dataclasses.replace(base, **{k: float(v) for k, v in zip(self.names, x)})

    def refine(self, base, d0: float) -> tuple[float, object]:
        """Bounded Nelder-Mead from ``base`` (at distance ``d0``): (distance, θ), no worse than the start."""
        from scipy.optimize import minimize

        max_evals = self.config.max_evals if self.config.max_evals is not None else (100 if self.planar else 40)
        u0 = (np.array([getattr(base, k) for k in self.names]) - self.lo) / (self.hi - self.lo)
        simplex = [u0]
        for i in range(len(u0)):  # a step of 0.15 along each axis, into the box
            v = u0.copy()
            v[i] += -0.15 if u0[i] > 0.5 else 0.15
            simplex.append(v)
        options = {"maxfev": max_evals, "initial_simplex": np.asarray(simplex), "xatol": 1e-3, "fatol": 1e-6}
        res = minimize(lambda u: self(self.with_u(base, u)), u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(u0),
                       options=options)
        if res.fun < d0:
            return float(res.fun), self.with_u(base, res.x)
        return d0, base

    def reported(self, d: float, params) -> float:
        """The distance a search reports at θ: ``d`` in 3D, 1 - IoU of the silhouettes in 2D."""
        if self.planar:
            return silhouette_iou_distance((self.V, self.F), self.member(params), self.config.resolution)
        return d


def family_distance(mesh, category: str, starts: Sequence = (),
                    config: FamilyFitConfig = FamilyFitConfig()) -> FamilyFit:
    """Distance from ``mesh`` to the closest member of family ``category``: the best of one search per start.

    Args:
        mesh: a :class:`~apap_mi.geometry.Mesh` or (V, F); planar (z = 0) for a 2D mesh.
        category: an APAP-Synth category.
        starts: θ values to start a search from (the results tables: θ and θ' of the edit); with none,
            one search from the family samples alone.
        config: the search's sizes.
    """
    t0 = time.perf_counter()
    objective = FamilyObjective(mesh, category, config)
    samples = [objective.family.sample(config.seed * 1000 + k) for k in range(config.n_candidates)]
    sampled = [(objective(p), k, p) for k, p in enumerate(samples)]
    refined: dict[int, tuple[float, object]] = {}  # searches whose best start is the same sample end alike
    searches = []
    for start in list(starts) or [None]:
        scored = ([(objective(start), -1, start)] if start is not None else []) + sampled
        d0, k, base = min(scored, key=lambda t: t[0])  # the first of equals: the start, then samples in order
        if k not in refined or k < 0:
            d, params = objective.refine(base, d0)
            refined[k] = (objective.reported(d, params), params)
        searches.append(refined[k])
    distance, params = min(searches, key=lambda s: s[0])
    return FamilyFit(distance=float(distance), params=params, evaluations=objective.evaluations,
                     seconds=time.perf_counter() - t0)
