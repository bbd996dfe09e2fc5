"""A procedural object family: typed parameters with plausible ranges, sampling, building, edits.

A family's parameters θ are a frozen dataclass whose fields carry their plausible range in their
metadata (declared with :func:`param`). ``build(θ)`` unions the family's parts and remeshes them
(:func:`apap_mi.synth.primitives.assemble`); ``edits(θ)`` lists one-parameter changes θ -> θ' whose
plausible answer is build(θ'), each with a semantic handle point on the part that moves and a
semantic anchor point that the change leaves in place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from apap_mi.geometry.mesh import Mesh, Normalization, unit_box
from apap_mi.synth.primitives import Part, assemble, label_vertices, union_arrays


def param(default: float, lo: float, hi: float, doc: str, integer: bool = False, shape: bool = True):
    """A dataclass field with its plausible range ``[lo, hi]`` (metres unless the doc says otherwise).

    ``shape=False`` marks a style parameter (a colour palette) that the distance to a family does not
    fit.
    """
    if not lo <= default <= hi:
        raise ValueError(f"default {default} outside its range [{lo}, {hi}]")
    return field(default=default, metadata={"range": (lo, hi), "integer": integer, "shape": shape, "doc": doc})


def ranges(params_type) -> dict[str, tuple[float, float]]:
    """Field name -> (lo, hi) of a parameter dataclass."""
    return {f.name: f.metadata["range"] for f in dataclasses.fields(params_type)}


def shape_fields(params_type) -> list[str]:
    """Names of the continuous shape parameters (those a fit over the family optimises)."""
    return [f.name for f in dataclasses.fields(params_type) if f.metadata["shape"] and not f.metadata["integer"]]


def as_dict(params) -> dict[str, float | int]:
    """θ as a JSON-ready dict."""
    return {k: (int(v) if isinstance(v, (int, np.integer)) else float(v)) for k, v in dataclasses.asdict(params).items()}


@dataclass(frozen=True)
class Turn:
    """An edit that turns the moving parts: the handle's rotation, pivot and fade-out width.

    The rotation is ``axis(θ) * (θ'[param] - θ[param])`` (the parameter an angle in radians). For a
    joint (a leg at its hip) the pivot is the root of the part that turns (on the leg's axis, where
    the leg meets the body: the fade of :mod:`apap_mi.transforms` starts at the surface nearest the
    pivot) and ``radius`` about a limb's width; for a bend (a tail curling) the pivot is the handle
    point itself and ``radius`` the length of the part that bends.

    Attributes:
        axis: θ -> (3,) unit rotation axis (metres frame, +y up).
        pivot: θ -> (3,) metres: where the turn starts to fade.
        radius: θ -> metres: geodesic width over which the rotation fades out beyond the pivot.
    """

    axis: Callable[[object], np.ndarray]
    pivot: Callable[[object], np.ndarray]
    radius: Callable[[object], float]

    def rotation(self, params, edited, name: str) -> np.ndarray:
        """(3,) axis-angle of the change θ -> θ' of parameter ``name``."""
        a = np.asarray(self.axis(params), dtype=np.float64)
        return a / np.linalg.norm(a) * (getattr(edited, name) - getattr(params, name))


@dataclass(frozen=True)
class EditSpec:
    """A meaningful one-parameter change and where it acts.

    Attributes:
        param: the field of θ that changes.
        up_name / down_name: the edit's name when the parameter grows / shrinks ("taller" / "shorter").
        handle: θ -> (3,) a semantic point on the moving part (metres), e.g. a corner of the table top.
        anchor: θ -> (3,) a semantic point the edit leaves in place (metres), e.g. the bottom of a foot,
            or (A, 3) several (the feet that stay on the floor). The intended shape build(θ') is
            translated so that the first anchor(θ') lands on anchor(θ).
        moving_parts: names of the parts the handle may lie on.
        factor: relative change: θ'[param] = θ[param] * factor, or / factor if that leaves the range.
        step: an absolute change instead (an angle): θ'[param] = θ[param] + step, or - step (at most down
            to the range's end) if that leaves the range.
        turn: for an articulation or a bend, the rotation the handle carries (:class:`Turn`).
    """

    param: str
    up_name: str
    down_name: str
    handle: Callable[[object], np.ndarray]
    anchor: Callable[[object], np.ndarray]
    moving_parts: tuple[str, ...]
    factor: float = 1.3
    step: float | None = None
    turn: Turn | None = None


@dataclass(frozen=True)
class Family:
    """A category of objects whose plausible variation is written as parameters θ.

    Attributes:
        name: the category ("floor_lamp").
        object_name: what the object is called in prompts ("floor lamp").
        params_type: the frozen dataclass of θ, fields declared with :func:`param`.
        parts: θ -> the object's parts (metres, standing on y = 0).
        edit_specs: the family's meaningful edits.
        n_vertices: aimed-at vertex count of built meshes.
        max_edge: θ -> the longest edge that still resolves the thinnest round part (e.g. a tenth of a
            pole's circumference), or None; it wins over ``n_vertices`` where it is shorter.
    """

    name: str
    object_name: str
    params_type: type
    parts: Callable[[object], list[Part]]
    edit_specs: tuple[EditSpec, ...]
    n_vertices: int = 6000
    max_edge: Callable[[object], float] | None = None

    def sample(self, seed: int):
        """θ drawn uniformly from the plausible ranges with ``numpy.random.default_rng(seed)``."""
        rng = np.random.default_rng(seed)
        values = {}
        for f in dataclasses.fields(self.params_type):
            lo, hi = f.metadata["range"]
            if f.metadata["integer"]:
                values[f.name] = int(rng.integers(int(lo), int(hi) + 1))
            else:
                values[f.name] = float(rng.uniform(lo, hi))
        return self.params_type(**values)

    def check(self, params) -> None:
        if not isinstance(params, self.params_type):
            raise TypeError(f"{self.name} expects {self.params_type.__name__}, got {type(params).__name__}")
        for name, (lo, hi) in ranges(self.params_type).items():
            v = getattr(params, name)
            if not lo - 1e-9 <= v <= hi + 1e-9:
                raise ValueError(f"{self.name}: {name} = {v} lies outside its plausible range [{lo}, {hi}]")

    def build_raw(self, params, remesh: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Part]]:
        """V (V, 3) metres, F (F, 3), part label per vertex (V,), and the parts.

        ``remesh=False`` skips the remeshing: the exact union, watertight but with the booleans'
        slivers, built in milliseconds (enough for renders and surface samples, not for deformation).
        """
        self.check(params)
        parts = self.parts(params)
        if not remesh:
            V, F = union_arrays(parts)
            return V, F, label_vertices(V, parts), parts
        max_edge = self.max_edge(params) if self.max_edge is not None else np.inf
        V, F, labels = assemble(parts, n_vertices=self.n_vertices, max_edge=max_edge)
        return V, F, labels, parts

    def build(self, params, remesh: bool = True) -> Mesh:
        """build(θ): one connected watertight manifold mesh, normalised to the unit cube, part colours.

        The mesh's ``normalization`` is the identity: the unit cube is the frame of every file the
        synthesiser writes (:func:`apap_mi.geometry.unit_box` of the raw vertices converts from metres). ``remesh=False``:
        see :meth:`build_raw`.
        """
        V, F, labels, parts = self.build_raw(params, remesh)
        return self.mesh_from_raw(V, F, labels, parts, unit_box(V, what=f"the {self.name}"))

    def mesh_from_raw(self, V, F, labels, parts, frame: Normalization) -> Mesh:
        """The mesh of raw vertices ``V`` (V, 3) metres mapped into ``frame`` (metres -> unit cube)."""
        colors = np.asarray([parts[i].color for i in labels], dtype=np.float32)
        return Mesh(V=frame.to_unit(V), F=F, colors=colors, name=self.name, object_name=self.object_name)

    def edits(self, params) -> list[tuple[str, object]]:
        """[(name, θ')] for each edit spec: the parameter scaled by ``factor`` (or moved by ``step``) up, or
        down if up leaves its range."""
        return [(name, edited) for name, edited, _ in self.edits_with_specs(params)]

    def edits_with_specs(self, params) -> list[tuple[str, object, EditSpec]]:
        """[(name, θ', spec)]: :meth:`edits` with the spec that says where each edit acts."""
        out = []
        r = ranges(self.params_type)
        for spec in self.edit_specs:
            v = getattr(params, spec.param)
            lo, hi = r[spec.param]
            if spec.step is not None:
                up, down = v + spec.step, v - spec.step
            else:
                up, down = v * spec.factor, v / spec.factor
            if up <= hi:
                name, new = spec.up_name, up
            else:
                name, new = spec.down_name, max(down, lo)
            out.append((name, dataclasses.replace(params, **{spec.param: new}), spec))
        return out

    def edit_spec(self, params, edit_name: str):
        """(θ', spec) of the edit called ``edit_name`` for θ."""
        found = [(e, s) for n, e, s in self.edits_with_specs(params) if n == edit_name]
        if not found:
            names = [n for n, _, _ in self.edits_with_specs(params)]
            raise KeyError(f"{self.name} has no edit '{edit_name}' for these parameters; available: {names}")
        return found[0]
