"""The SecondStage may refine the L_h result, not replace it: a trust region on the prior's change.

A prior that does not know a shape (the embedded prior knows nine furniture and container families)
pulls it towards what it knows: an animal's head and neck dissolve into a box. The FirstStage result
J_1 (the L_h-only deformation) already meets the handles; the SecondStage's J_2 adds the prior's
change. Because the anchored Poisson solve is linear in J with fixed anchor targets,

    V*(J_1 + alpha (J_2 - J_1)) = V_1 + alpha (V_2 - V_1),

so the prior's change can be scaled back exactly, without another solve. Alg. 1 applies it where the
prior has no model of the object (``Prior.knows_object``: the embedded prior's categories), since
silhouette IoU cannot tell a correction from a loss: straightening a chair's tilted seat moves thin
parts by a few pixels and costs as much IoU as squashing a horse. :func:`trust_region` keeps
the largest alpha in [0, 1] whose silhouettes (every view of the optimisation's rig) overlap those of
V_1 with IoU >= ``min_iou``: a small change of the outline, not an erased part. alpha < 1 is reported, so the user knows the prior was
held back, and alpha = 0 means that the result is the L_h-only deformation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

Silhouettes = Callable[[np.ndarray], np.ndarray]
"""V (N, 3) -> boolean coverage masks (views, H, W)."""


@dataclass(frozen=True)
class TrustResult:
    alpha: float
    """Fraction of the prior's change kept: V = V_1 + alpha (V_2 - V_1)."""
    iou: float
    """Mean silhouette IoU of the kept result with the FirstStage (L_h-only) result."""
    iou_unscaled: float
    """The same for the SecondStage result as optimised (alpha = 1)."""
    min_iou: float
    """The threshold."""

    @property
    def held_back(self) -> bool:
        return self.alpha < 1.0

    def to_dict(self) -> dict:
        return {**asdict(self), "held_back": self.held_back}

    def message(self, mesh_name: str) -> str:
        if not self.held_back:
            return ""
        what = ("the result is the L_h-only deformation" if self.alpha == 0.0
                else f"{self.alpha:.0%} of its change was kept")
        return (f"the prior changed the outline of '{mesh_name}' far from the L_h-only result (silhouette IoU "
                f"{self.iou_unscaled:.2f} < {self.min_iou}): it does not seem to know this shape, so {what}. "
                "--trust-iou 0 turns this check off")


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over views of |a & b| / |a | b| for boolean masks (views, H, W); empty views count 1."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    inter = (a & b).reshape(len(a), -1).sum(axis=1)
    union = (a | b).reshape(len(a), -1).sum(axis=1)
    return float(np.mean(np.where(union > 0, inter / np.maximum(union, 1), 1.0)))


def trust_region(V1: np.ndarray, V2: np.ndarray, silhouettes: Silhouettes, min_iou: float,
                 bisections: int = 6) -> TrustResult:
    """The largest alpha in [0, 1] (to 2^-bisections) with IoU(V_1 + alpha (V_2 - V_1), V_1) >= min_iou.

    Assumes the IoU falls as alpha grows (checked at the ends; in between, bisection finds one
    boundary). ``min_iou`` 0 keeps alpha = 1 without rendering.
    """
    if not 0.0 <= min_iou <= 1.0:
        raise ValueError(f"min_iou must lie in [0, 1], got {min_iou}")
    V1, V2 = np.asarray(V1, dtype=np.float64), np.asarray(V2, dtype=np.float64)
    if min_iou == 0.0:
        return TrustResult(1.0, float("nan"), float("nan"), min_iou)
    ref = silhouettes(V1)
    iou_at = lambda alpha: silhouette_iou(silhouettes(V1 + alpha * (V2 - V1)), ref)  # noqa: E731
    full = iou_at(1.0)
    if full >= min_iou:
        return TrustResult(1.0, full, full, min_iou)
    lo, hi, iou_lo = 0.0, 1.0, 1.0
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        value = iou_at(mid)
        if value >= min_iou:
            lo, iou_lo = mid, value
        else:
            hi = mid
    return TrustResult(lo, iou_lo, full, min_iou)


@dataclass(frozen=True)
class GateResult:
    """Whether the SecondStage has something to correct: the prior's view of the L_h result and the source."""

    error_source: float
    """The prior's denoising error of the source's renders (``Prior.denoising_error``)."""
    error_first: float
    """The same for the FirstStage (L_h-only) result."""
    min_gap: float
    """The threshold on the relative gap."""

    @property
    def gap(self) -> float:
        """(error_first - error_source) / error_source: how much less plausible the L_h result looks."""
        return (self.error_first - self.error_source) / self.error_source

    @property
    def runs_second_stage(self) -> bool:
        return self.gap >= self.min_gap

    def to_dict(self) -> dict:
        return {**asdict(self), "gap": self.gap, "runs_second_stage": self.runs_second_stage}

    def message(self, mesh_name: str) -> str:
        return (f"the prior finds the L_h result of '{mesh_name}' about as plausible as the source (denoising "
                f"error {self.gap:+.1%} against it, under the {self.min_gap:.0%} that calls for a correction), so "
                "the SecondStage was skipped and the result is the L_h one; --min-prior-gap 0 runs it anyway")


def prior_gate(error_source: float, error_first: float, min_gap: float) -> GateResult:
    """Run the SecondStage only where the prior finds the L_h result at least ``min_gap`` (relative) less
    plausible than the source.

    The source is the user's own shape, plausible by definition; an L_h result that the prior scores as
    well leaves SDS nothing to correct, only noise to add (APAP-Synth validation edits:
    ``experiments/results/gate_validation.md``; its threshold: ``gate_threshold.md``).
    """
    if not (error_source > 0 and math.isfinite(error_source) and math.isfinite(error_first)):
        raise ValueError(f"denoising errors must be finite and the source's positive, got {error_source}, {error_first}")
    if not min_gap >= 0:
        raise ValueError(f"min_gap must be >= 0, got {min_gap}")
    return GateResult(float(error_source), float(error_first), float(min_gap))


@dataclass(frozen=True)
class Safeguards:
    """What the SecondStage's safeguards decided in one run (``Result.safeguards``; report.json's
    "safeguards"). Each field is None where its safeguard was not consulted."""

    skip_reason: str | None = None
    """Why the SecondStage was skipped before it began: the preset skips it in this dimension
    (``DeformConfig.skip_second_stage``), or the prior has no model of the object (``DeformConfig.skip_unknown``)."""
    gate: GateResult | None = None
    """The gate's errors and decision (``DeformConfig.min_prior_gap``, where the prior knows the object)."""
    trust_region: TrustResult | None = None
    """How much of the SecondStage's change the trust region kept (``DeformConfig.trust_iou``, where the
    prior does not know the object)."""
    trust_region_off: str | None = None
    """Why the trust region was not applied though it is on (the prior knows the object)."""

    @property
    def skipped_second_stage(self) -> bool:
        """The result is the L_h one because a safeguard stopped the SecondStage before it began."""
        return self.skip_reason is not None or (self.gate is not None and not self.gate.runs_second_stage)

    def to_dict(self) -> dict:
        return {"skipped_second_stage": self.skipped_second_stage, "skip_reason": self.skip_reason,
                "gate": self.gate.to_dict() if self.gate is not None else None,
                "trust_region": self.trust_region.to_dict() if self.trust_region is not None else None,
                "trust_region_off": self.trust_region_off}
