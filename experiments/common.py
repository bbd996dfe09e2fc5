"""Shared machinery of the experiment scripts: edits, methods, a resumable batch runner, metrics, tables.

An experiment is a list of *tasks* (one edit of one mesh: an APAP-Synth edit built on the fly, or an
APAP-Bench keypoint folder) times a list of *methods* (ARAP, APAP and its ablations). Every run lives in

    <runs>/<settings tag>/<task id>/case.json + case.npz      the source, the edit, the intended shape
    <runs>/<settings tag>/<task id>/<method>/                 deform's outputs (deformed.obj, report.json, ...)
        result.npz       the deformed vertices (normalised units)
        giqa.npy         the canonical renders scored by k-NN GIQA (uint8)
        metrics.json     written last: a folder with it is a finished run, kept by a resumed batch

so an interrupted batch resumes where it stopped, and two scripts with the same settings (Table 1 and
the ablation grid) share their runs. The settings tag names the prior, its weights' fingerprint and
the reduced iteration counts, so runs with other settings are never mixed up; a finished run whose
``report.json`` shows other preset values than its method resolves to now (a changed row of
``apap_mi.presets``) is moved to ``<method>.stale`` and run again. Tasks run through
:func:`apap_mi.batch.execute`: one after another here, in N worker processes (``--jobs N``) or as Ray tasks
(``--ray [auto|ADDRESS]``, each asking for ``--cpus/--gpus/--memory``), all methods of a task in a row,
a lost worker's task tried again (``--retries``).

What a table reports is computed by ``apap_mi.metrics``: :func:`apap_mi.metrics.edit_metrics` per run
(handle error, distance to the intended shape build(θ'), distance to the family by searches started
from θ and θ') and :func:`apap_mi.metrics.giqa_of_shape` (k-NN GIQA, k = 12, of the run's saved
renders against renders of family samples with the reference seeds of ``apap_mi.synth.benchmark``).
The APAP-Synth edits are those of :func:`apap_mi.synth.benchmark.benchmark_edits`. This module holds
the plumbing: the methods, the batch runner, the run folders, the tables and the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import platform
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

import apap_mi  # noqa: E402,F401  (selects libLLVM before anything imports drjit)
from apap_mi.config import default_device  # noqa: E402
from apap_mi.presets import FIELDS as PRESET_FIELDS  # noqa: E402
from apap_mi.presets import FIELD_DEFAULTS, FIRST_STAGE_FIELDS  # noqa: E402
from apap_mi.presets import default_preset, describe, preset  # noqa: E402
from apap_mi.synth.benchmark import BENCHMARK_SEED_START, BenchmarkEdit  # noqa: E402

RESULTS = REPO / "experiments" / "results"
"""Where the tables and figures that are kept in the repository go."""
RUNS = REPO / "experiments" / "runs"
"""Default root of the per-edit run folders (not versioned)."""

N_REFERENCE = 200
"""Family renders per category in the GIQA reference set of a full (not --quick) run."""


# ----------------------------------------------------------------------------------------------
# Methods


@dataclass(frozen=True)
class Method:
    """One row of a comparison: ARAP, or Alg. 1 with some :class:`apap_mi.deform.DeformConfig` fields changed."""

    key: str
    """Folder name of its runs."""
    label: str
    """Row name in tables and figures."""
    arap: bool = False
    """libigl ARAP (the paper's baseline) instead of Alg. 1."""
    oracle: bool = False
    """Alg. 1 with the SecondStage's prior replaced by a pull towards renders of the intended shape build(θ')
    (:class:`experiments.oracle.IntendedImagePrior`): a ceiling of what the SecondStage could reach with a
    prior whose images were right, not a method (2D APAP-Synth edits only)."""
    oracle_size: int | None = None
    """The working size (px) at which the ceiling compares the renders; None: the embedded prior's."""
    exemplars: str | None = None
    """Alg. 1 with the exemplar prior of this folder (relative to the repository; :mod:`apap_mi.prior.exemplar`)
    in place of the embedded DDPM, with the embedded DDPM's preset and ``overrides``."""
    exemplar_neighbours: int | None = None
    """The exemplar prior's k (``ExemplarConfig.neighbours``); None: the folder's own."""
    overrides: tuple[tuple[str, object], ...] = ()
    """DeformConfig fields set for this method (the ablation switch)."""


_RUN_SECOND = (("skip_second_stage", False),)
"""Run the SecondStage where the preset skips it (the embedded prior in 3D): for the methods that measure it."""

_TWO_DRAWS = (("sds_draws", 2),)
"""Two (t, eps) draws per gradient, as the embedded preset had in 2D until it took one with DDS: for the methods
whose runs were made with two."""

_SDS = (("sds_variant", "sds"),) + _TWO_DRAWS
"""The paper's SDS in the SecondStage, where the 2D preset now uses DDS (with two draws, as then): for the methods
whose runs measured SDS."""

_DDS_ONE_DRAW = (("sds_variant", "dds"), ("sds_draws", 1))
"""The 2D preset's SecondStage step (DDS, one draw), pinned: for the methods that vary one setting beside it."""

_V1 = (("optimizer_second", "adam"), ("lr_second", 3e-4), ("min_prior_gap", 0.0)) + _RUN_SECOND + _SDS
"""The embedded preset's SecondStage before uniform Adam, the gate and, in 3D, the skip (v1)."""

_EXEMPLARS = "apap_mi/data/exemplar_prior"
"""The shipped exemplar set (the runs of validation_exemplar*.md used a copy of it in experiments/runs/exemplar)."""
_PRIOR_ALONE = (("w_sds", 1.0), ("w_contact", 0.0), ("w_symmetry", 0.0))
"""The SecondStage's SDS term without the ground contact and symmetry terms (the 3D exemplar row has those and no SDS):
for the methods that measure a prior alone."""
_EXEMPLAR_RUN = (("min_prior_gap", 0.0), ("lora", False)) + _RUN_SECOND + _PRIOR_ALONE
"""No gate (its threshold is the DDPM's), no LoRA (the exemplar prior has no instance adaptation), the prior alone."""
_EXEMPLAR_SDS = (("sds_variant", "sds"), ("sds_draws", 1)) + _EXEMPLAR_RUN
"""The paper's SDS with one draw, no gate, no LoRA."""

METHODS: dict[str, Method] = {m.key: m for m in (
    Method("arap", "ARAP", arap=True),
    Method("lh_only", "Ours (L_h only)", overrides=(("stages", "first"),)),
    Method("no_lora", "Ours (no LoRA)", overrides=(("lora", False),)),
    Method("second_only", "Ours (SecondStage only)", overrides=(("stages", "second"),)),
    Method("arap_init", "Ours (ARAP init.)", overrides=(("init", "arap"),)),
    Method("poisson_init", "Ours (Poisson init.)", overrides=(("init", "poisson"),)),
    Method("ours", "Ours"),
    # The embedded preset before uniform Adam and the gate in 2D (gate_validation.md) and before the skip in
    # 3D (validation_3d.md), pinned: its runs were moved here from "ours" when the preset changed.
    Method("ours_embedded_v1", "Ours v1 (Adam, lr2 3e-4)", overrides=_V1),
    # The embedded prior on an object it has no category for, run anyway (its default skips the SecondStage
    # there): the trust region holds its change back (experiments/results/outside_family.md).
    Method("ours_no_skip", "Ours (--no-skip-unknown: trust region)",
           overrides=(("skip_unknown", False),) + _RUN_SECOND + _SDS),
    # ... and the same with the current 2D preset's delta denoising score (what --no-skip-unknown runs now in 2D).
    Method("ours_no_skip_dds", "Ours (DDS, --no-skip-unknown)",
           overrides=(("skip_unknown", False), ("sds_variant", "dds")) + _TWO_DRAWS + _RUN_SECOND),
    # ... and whatever the embedded preset does now with --no-skip-unknown (and, in 3D, --no-skip-second-stage).
    Method("ours_unknown", "Ours (--no-skip-unknown)", overrides=(("skip_unknown", False),) + _RUN_SECOND),
    Method("ours_unknown_res", "Ours (--no-skip-unknown, LoRA + resnets)",
           overrides=(("skip_unknown", False), ("lora_scope", "attention+resnets")) + _RUN_SECOND),
    # The paper's SecondStage as it stands in the supplementary, whatever the prior's own preset says.
    Method("ours_paper", "Ours (paper's SecondStage)", overrides=(("preset", "paper"),)),
    # How strongly the SDS term acts (experiments/results/sds_strength.md): Adam normalises steps, so
    # the SecondStage learning rate bounds how far the prior moves J; w_sds only reweighs it against L_h.
    # These changed the paper's SecondStage (the embedded prior's default then), so they pin preset "paper".
    Method("ours_lr2_3e-4", "Ours (SecondStage lr 3e-4)", overrides=(("preset", "paper"), ("lr_second", 3e-4))),
    Method("ours_lr2_1e-4", "Ours (SecondStage lr 1e-4)", overrides=(("preset", "paper"), ("lr_second", 1e-4))),
    Method("ours_wsds_0.3", "Ours (w_sds 0.3)", overrides=(("preset", "paper"), ("w_sds", 0.3))),
    # Which noise levels the prior is asked about: at high t the 48 px prior sees only a blurred silhouette.
    Method("ours_tmax_0.5", "Ours (SDS t_max 0.5)", overrides=(("preset", "paper"), ("sds_t_max", 0.5))),
    Method("ours_tmax_0.3", "Ours (SDS t_max 0.3)", overrides=(("preset", "paper"), ("sds_t_max", 0.3))),
    Method("ours_tmax_0.5_lr2_3e-4", "Ours (t_max 0.5, lr2 3e-4)",
           overrides=(("preset", "paper"), ("sds_t_max", 0.5), ("lr_second", 3e-4))),
    # Lower-variance, smoother SecondStage steps (issue: the embedded prior must not lose to L_h only):
    # two (t, eps) draws per gradient and the Large Steps preconditioner on J.
    Method("ours_smooth", "Ours (t_max 0.5, lr2 3e-4, 2 draws, smooth 0.05)",
           overrides=(("sds_t_max", 0.5), ("lr_second", 3e-4), ("sds_draws", 2), ("smooth_length", 0.05))
           + _RUN_SECOND + _SDS),
    # A decreasing timestep schedule on top of the embedded preset of the time (v1, pinned as above; t_max
    # 0.5 falls to this at the end).
    Method("ours_anneal_0.25", "Ours (t_max 0.5 falling to 0.25)", overrides=_V1 + (("sds_t_max_end", 0.25),)),
    Method("ours_anneal_0.1", "Ours (t_max 0.5 falling to 0.1)", overrides=_V1 + (("sds_t_max_end", 0.1),)),
    # Large Steps' uniform Adam in the SecondStage: one step normaliser for all of J, so faces that SDS
    # pushes weakly (where L_h is flat) move proportionally less; it needs a larger lr than Adam.
    Method("ours_uadam_1e-3", "Ours (uniform Adam 1e-3)",
           overrides=(("optimizer_second", "uniform_adam"), ("lr_second", 1e-3)) + _RUN_SECOND + _SDS),
    Method("ours_uadam_3e-3", "Ours (uniform Adam 3e-3)",
           overrides=(("optimizer_second", "uniform_adam"), ("lr_second", 3e-3)) + _RUN_SECOND + _SDS),
    # ... and the gate: no SecondStage where the prior finds the L_h result within 10% as plausible as the source.
    Method("ours_uadam_gate", "Ours (uniform Adam + gate)",
           overrides=(("optimizer_second", "uniform_adam"), ("lr_second", 1e-3), ("min_prior_gap", 0.1))
           + _RUN_SECOND + _SDS),
    # ... with four (t, eps) draws per SDS gradient instead of two: half the variance of each step.
    Method("ours_draws_4", "Ours (4 SDS draws)", overrides=(("sds_draws", 4),) + _RUN_SECOND + _SDS),
    # Handles (and anchors) grown into regions of radius 0.04 in 3D (the paper grows handles in 2D only, and
    # r = 0.01 is under one edge of the 3D APAP-Synth meshes): the SDS term then cannot pull a spike out at a
    # single pinned vertex. L_h only with the same regions is its baseline.
    Method("ours_region_0.04", "Ours (regions r 0.04)",
           overrides=(("region_handles", True), ("region_radius", 0.04)) + _RUN_SECOND + _SDS),
    Method("lh_only_region_0.04", "Ours (L_h only, regions r 0.04)",
           overrides=(("stages", "first"), ("region_handles", True), ("region_radius", 0.04))),
    # The delta denoising score against the source's renders in place of SDS (Hertz et al. 2023): the prior's
    # pull on the source itself cancels, so the source is a fixed point and only the change from it is judged.
    Method("ours_dds", "Ours (DDS)", overrides=(("sds_variant", "dds"),) + _TWO_DRAWS + _RUN_SECOND),
    # ... with one (t, eps) draw per gradient instead of two: DDS has far less variance than SDS, and one draw
    # halves the denoiser's batch (the 2D time bar).
    Method("ours_dds_1draw", "Ours (DDS, 1 draw)", overrides=_DDS_ONE_DRAW + _RUN_SECOND),
    # ... with twice the uniform-Adam step: the source being DDS's fixed point, a larger step may move the parts
    # the prior corrects (a leg's length) further without the drift a larger SDS step brought.
    Method("ours_dds_lr2_2e-3", "Ours (DDS, lr2 2e-3)",
           overrides=_DDS_ONE_DRAW + (("lr_second", 2e-3),) + _RUN_SECOND),
    # ... with a stronger (s 10) or weaker (s 1) classifier-free guidance than the prior's s = 3: how much the
    # class-specific part of the difference from the source weighs (uniform Adam keeps the step's size).
    Method("ours_dds_cfg_10", "Ours (DDS, guidance 10)",
           overrides=_DDS_ONE_DRAW + (("sds_guidance_scale", 10.0),) + _RUN_SECOND),
    Method("ours_dds_cfg_1", "Ours (DDS, guidance 1)",
           overrides=_DDS_ONE_DRAW + (("sds_guidance_scale", 1.0),) + _RUN_SECOND),
    # ... the 2D default without its gate: every edit runs the SecondStage, so the gate's threshold can be set
    # afresh for other weights from what the SecondStage did (gate_signals.py gives the gaps).
    Method("ours_dds_1draw_nogate", "Ours (DDS, 1 draw, no gate)",
           overrides=_DDS_ONE_DRAW + (("min_prior_gap", 0.0),) + _RUN_SECOND),
    # ... with DDS scored against the prior's 3-step DDIM denoising instead of its one-step prediction (a cleaner
    # target image than one noise prediction: the bowed thin parts and the slant the one-step runs leave).
    Method("ours_dds_k3_nogate", "Ours (DDS, 3-step denoising, no gate)",
           overrides=_DDS_ONE_DRAW + (("min_prior_gap", 0.0), ("sds_denoise_steps", 3)) + _RUN_SECOND),
    # ... seen from the 2D camera at distance 1.5 instead of 1 (rig 2d_far): the object fills the middle two thirds of
    # the frame, so the parts an edit moves past the unit square (a wider mug, a taller table's top) stay in view.
    Method("ours_dds_1draw_nogate_far", "Ours (DDS, 1 draw, no gate, camera at 1.5)",
           overrides=_DDS_ONE_DRAW + (("min_prior_gap", 0.0), ("rig", "2d_far")) + _RUN_SECOND),
    # The ceiling of the 2D SecondStage: the default's update rule, schedule and renders, with a prior that knows the
    # answer (experiments/oracle.py), at the embedded prior's working size; no LoRA, no gate (neither applies).
    Method("oracle_intended", "Ceiling (prior = renders of build(θ'))", oracle=True,
           overrides=(("sds_variant", "sds"), ("sds_draws", 1), ("min_prior_gap", 0.0), ("lora", False))),
    # ... comparing at 16 px instead of 48: a prior that would know only the coarse shape, but know it right.
    Method("oracle_intended_16", "Ceiling at 16 px", oracle=True, oracle_size=16,
           overrides=(("sds_variant", "sds"), ("sds_draws", 1), ("min_prior_gap", 0.0), ("lora", False))),
    # The exemplar prior (apap_mi/prior/exemplar.py, the shipped set): the exact denoiser of renders of the training seeds
    # in place of the embedded DDPM, with the 2D default's SecondStage (DDS, one draw) or the paper's SDS; no gate, no
    # LoRA; k 0 (the exemplars themselves) or 16 (a local Gaussian of the 16 nearest, manifold Parzen windows: a shape
    # between exemplars along the family's variation is a likely one; the shipped setting).
    Method("exemplar_dds_nogate", "Exemplar prior (DDS, no gate)", exemplars=_EXEMPLARS, exemplar_neighbours=0,
           overrides=_DDS_ONE_DRAW + _EXEMPLAR_RUN),
    Method("exemplar_sds_nogate", "Exemplar prior (SDS, no gate)", exemplars=_EXEMPLARS, exemplar_neighbours=0,
           overrides=_EXEMPLAR_SDS),
    Method("exemplar_k16_sds_nogate", "Exemplar prior (k 16, SDS, no gate)", exemplars=_EXEMPLARS, exemplar_neighbours=16,
           overrides=_EXEMPLAR_SDS),
    # ... with each render the prior scores framed around the deformed shape's own unit box (sds_frame 'shape'), as
    # the priors' training renders are: the prior then judges the shape's proportions, not its size in the source's frame.
    Method("exemplar_k16_sds_framed_nogate", "Exemplar prior (k 16, SDS, framed, no gate)", exemplars=_EXEMPLARS,
           exemplar_neighbours=16, overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"),)),
    # ... with t at most 0.25 instead of 0.5: at low noise the local Gaussian keeps what lies along the family's
    # variation and removes what lies across it; at higher noise it also pulls towards its neighbours' mean proportions.
    Method("exemplar_k16_sds_framed_t025_nogate", "Exemplar prior (k 16, SDS, framed, t ≤ 0.25, no gate)",
           exemplars=_EXEMPLARS, exemplar_neighbours=16,
           overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"), ("sds_t_max", 0.25))),
    # In 3D: the shipped set's exemplars of the 3D rig's four views (seeds 0-299; ExemplarPrior.for_rig), k 16, the paper's
    # SDS, framed or not, where the 3D preset skips the SecondStage. The runs of validation_exemplar_3d*.md used a set of
    # those exemplars alone (experiments/runs/exemplar/set3d_k16: the same renders in the same order).
    Method("exemplar3d_k16_sds_framed", "Exemplar prior, 3D views (k 16, SDS, framed)", exemplars=_EXEMPLARS,
           exemplar_neighbours=16, overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"),)),
    Method("exemplar3d_k16_sds", "Exemplar prior, 3D views (k 16, SDS)", exemplars=_EXEMPLARS,
           exemplar_neighbours=16, overrides=_EXEMPLAR_SDS),
    Method("exemplar3d_k16_sds_framed_t025", "Exemplar prior, 3D views (k 16, SDS, framed, t ≤ 0.25)",
           exemplars=_EXEMPLARS, exemplar_neighbours=16,
           overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"), ("sds_t_max", 0.25))),
    # ... the shipped 2D setting (k 16, SDS, framed) with two or four times the uniform-Adam step (lr_second 1e-3): on the
    # demo the free right foot of the table comes down steadily through the SecondStage, and has not arrived at its end.
    Method("exemplar_k16_sds_framed_lr2e-3_nogate", "Exemplar prior (k 16, SDS, framed, lr2 2e-3, no gate)",
           exemplars=_EXEMPLARS, exemplar_neighbours=16,
           overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"), ("lr_second", 2e-3))),
    Method("exemplar_k16_sds_framed_lr4e-3_nogate", "Exemplar prior (k 16, SDS, framed, lr2 4e-3, no gate)",
           exemplars=_EXEMPLARS, exemplar_neighbours=16,
           overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"), ("lr_second", 4e-3))),
    # The ground contact (apap_mi.geometry.contact): where an anchor rests on the ground, the SecondStage keeps the source's
    # other vertices on the ground at their height (L_c, w_contact 1, the weight of L_h). With the prior's default
    # SecondStage (run in 3D too, where the preset skips it), and without any prior (w_sds 0: L_h + L_c alone, no render),
    # which tells the contact's share from the prior's.
    Method("ours_contact", "Ours (+ ground contact)",
           overrides=(("w_sds", 1.0), ("w_contact", 1.0), ("w_symmetry", 0.0)) + _RUN_SECOND),
    Method("contact_only", "L_h + ground contact (no SDS)",
           overrides=(("w_contact", 1.0), ("w_sds", 0.0), ("w_symmetry", 0.0)) + _RUN_SECOND),
    # ... and the source's mirror planes kept (L_sym, w_symmetry 1, 10 or 100; apap_mi.geometry.symmetry): a corner dragged
    # up moves its mirror images alike, as the edits of made objects do; with the prior (w 10), and without (w_sds 0).
    Method("ours_contact_sym10", "Ours (+ ground contact, symmetry ×10)",
           overrides=(("w_sds", 1.0), ("w_contact", 1.0), ("w_symmetry", 10.0)) + _RUN_SECOND),
    Method("contact_sym_only", "L_h + ground contact + symmetry (no SDS)",
           overrides=(("w_contact", 1.0), ("w_symmetry", 1.0), ("w_sds", 0.0)) + _RUN_SECOND),
    Method("contact_sym10_only", "L_h + ground contact + symmetry ×10 (no SDS)",
           overrides=(("w_contact", 1.0), ("w_symmetry", 10.0), ("w_sds", 0.0)) + _RUN_SECOND),
    Method("contact_sym100_only", "L_h + ground contact + symmetry ×100 (no SDS)",
           overrides=(("w_contact", 1.0), ("w_symmetry", 100.0), ("w_sds", 0.0)) + _RUN_SECOND),
    # ... framed with k 0 (run on the first 4 validation edits only, not stored: experiments/README.md)
    Method("exemplar_sds_framed_nogate", "Exemplar prior (SDS, framed, no gate)", exemplars=_EXEMPLARS,
           exemplar_neighbours=0, overrides=_EXEMPLAR_SDS + (("sds_frame", "shape"),)),
    Method("exemplar_dds_framed_nogate", "Exemplar prior (DDS, framed, no gate)", exemplars=_EXEMPLARS,
           exemplar_neighbours=0, overrides=_DDS_ONE_DRAW + _EXEMPLAR_RUN + (("sds_frame", "shape"),)),
    # ... with the instance LoRA on the ResNet blocks' convolutions too, not only on the attention projections
    # (the embedded prior's only attention works at 6 x 6 pixels, too coarse to learn an instance's thin parts).
    Method("ours_dds_1draw_nogate_res", "Ours (DDS, 1 draw, no gate, LoRA + resnets)",
           overrides=_DDS_ONE_DRAW + (("min_prior_gap", 0.0), ("lora_scope", "attention+resnets")) + _RUN_SECOND),
    Method("ours_res", "Ours (LoRA + resnets)", overrides=(("lora_scope", "attention+resnets"),)),
    # ... with three times the Large Steps smoothing length of the SecondStage's gradient of J (the bowed stool legs,
    # shelves and outlines of the 24-edit gate study): the default's gate, so only the edits it lets through differ.
    Method("ours_smooth_0.15", "Ours (smoothing length 0.15)", overrides=(("smooth_length", 0.15),)),
    # ... with the gate at 0.05: the threshold gate_threshold.py chose for the 64 px candidate prior
    # (results/gate_threshold_prior64.md), whose gaps are smaller than the shipped prior's.
    Method("ours_gate_0.05", "Ours (gate 0.05)", overrides=(("min_prior_gap", 0.05),)),
    Method("ours_dds_nogate", "Ours (DDS, no gate)", overrides=(("sds_variant", "dds"), ("min_prior_gap", 0.0))
           + _TWO_DRAWS + _RUN_SECOND),
    Method("ours_dds_nolora", "Ours (DDS, no gate, no LoRA)",
           overrides=(("sds_variant", "dds"), ("min_prior_gap", 0.0), ("lora", False)) + _TWO_DRAWS + _RUN_SECOND),
    Method("ours_smooth_nolora", "Ours (as above, no LoRA)",
           overrides=(("sds_t_max", 0.5), ("lr_second", 3e-4), ("sds_draws", 2), ("smooth_length", 0.05),
                      ("lora", False)) + _RUN_SECOND + _SDS),
)}
"""Every method the scripts compare, by key."""


# ----------------------------------------------------------------------------------------------
# Run settings


@dataclass(frozen=True)
class RunSettings:
    """The DeformConfig fields shared by every Alg. 1 run of a batch; None means the paper's default."""

    prior: str = "tiny"
    """'tiny' (embedded DDPM), 'sd' (Stable Diffusion, needs ``model``) or 'none' (no SDS: every Alg. 1
    method reduces to L_h only; for tests of the machinery)."""
    model: str | None = None
    """Prior weights: a diffusers folder for 'sd', a ``train-prior`` folder for 'tiny' (default: shipped)."""
    iters_first: int = preset("sd", "2d").iters_first
    """M (the same in every preset; a number here keeps the run folders' names)."""
    iters_second: int | None = None
    """N (None: the preset's, ``apap_mi.presets``)."""
    lora_steps: int | None = None
    """LoRA steps (None: the preset's)."""
    resolution: int | None = None
    """Render resolution of the optimisation (None: the prior's preset)."""
    spp: int = 4
    """Samples per pixel of the differentiable renders."""
    seed: int = 0
    """Seed of Alg. 1's random choices."""
    device: str | None = None
    """Torch device of the optimisation; None: DeformConfig's default (``apap_mi.config.default_device``),
    which ``settings_from_args`` writes in, so a batch's tag names the device it ran on."""
    family_candidates: int = 12
    """Distance to the family: family samples of the coarse pass of each search (a metric setting)."""
    family_evals: int | None = None
    """Distance to the family: Nelder-Mead evaluations of each search (a metric setting); None: the
    metric's default (100 in 2D, 40 in 3D)."""

    def family_fit(self):
        """The :class:`apap_mi.metrics.FamilyFitConfig` of each search of the distance to the family."""
        from apap_mi.metrics import FamilyFitConfig

        return FamilyFitConfig(n_candidates=self.family_candidates, max_evals=self.family_evals)

    def deform_config(self, method: Method, object_name: str | None = None, lora_dir: str | None = None):
        """The method's DeformConfig. ``lora_dir``: the edit's released LoRA (APAP-Bench), loaded instead of
        training one where the method adapts the prior; the prompt then names the adapter's object, as the
        official runs do (its metadata.json), so ``object_name`` is not passed with it."""
        from apap_mi.deform import DeformConfig

        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("family_")}
        config = DeformConfig(**fields, object_name=object_name, frame_every=0, **dict(method.overrides))
        if lora_dir is not None and config.adapts:
            config = dataclasses.replace(config, lora_dir=lora_dir, object_name=None)
        return config

    def fingerprint(self) -> str:
        """What identifies the prior's weights: a hash of the tiny prior's weight file, the SD model's name."""
        if self.prior == "tiny":
            from apap_mi.prior.tiny import WEIGHTS_FILE, default_weights_dir

            path = (Path(self.model) if self.model else default_weights_dir()) / WEIGHTS_FILE
            if not path.is_file():
                raise SystemExit(
                    f"error: no embedded prior weights at {path}; train them with `apap-mi train-prior`, "
                    "pass --model DIR, or use --prior none (L_h only) to try the scripts")
            return hashlib.sha1(path.read_bytes()).hexdigest()[:10]
        if self.prior == "exemplar":
            from apap_mi.prior.exemplar import CONFIG_FILE, EXEMPLARS_FILE, default_exemplar_dir

            folder = Path(self.model) if self.model else default_exemplar_dir()
            if not (folder / EXEMPLARS_FILE).is_file():
                raise SystemExit(f"error: no exemplar set at {folder}; build one with experiments/exemplar_prior.py")
            config = (folder / CONFIG_FILE).read_bytes() if (folder / CONFIG_FILE).is_file() else b""
            return hashlib.sha1((folder / EXEMPLARS_FILE).read_bytes() + config).hexdigest()[:10]
        if self.prior == "sd":
            if not self.model:
                raise SystemExit("error: --prior sd needs --model PATH (a local Stable Diffusion 2.1-base folder)")
            return hashlib.sha1(str(Path(self.model).resolve()).encode()).hexdigest()[:10]
        return "none"

    def tag(self) -> str:
        """Folder name of this batch's runs: readable settings plus a hash of everything."""
        # The weights, not the folder they were read from, identify the prior (a copy gives the same runs).
        fields = {k: v for k, v in dataclasses.asdict(self).items() if k != "model"}
        blob = json.dumps({**fields, "weights": self.fingerprint()}, sort_keys=True)
        short = hashlib.sha1(blob.encode()).hexdigest()[:8]
        part = lambda v: "def" if v is None else str(v)  # noqa: E731
        return (f"{self.prior}-M{self.iters_first}-N{part(self.iters_second)}-L{part(self.lora_steps)}"
                f"-R{part(self.resolution)}-spp{self.spp}-s{self.seed}-{short}")

    def describe(self) -> dict:
        return {**dataclasses.asdict(self), "weights": self.fingerprint()}


def add_settings_arguments(p: argparse.ArgumentParser, quick: dict) -> None:
    """Flags of :class:`RunSettings`, ``--quick``, where tasks run (``--jobs``, ``--ray``, ...) and ``--runs``;
    ``quick`` holds the reduced values."""
    d = RunSettings()
    g = p.add_argument_group("Alg. 1 settings (default: the paper's; --quick: reduced)")
    g.add_argument("--prior", choices=("tiny", "exemplar", "sd", "none"), default=d.prior,
                   help="image prior (default: the embedded 'tiny'); 'none' only tests the machinery")
    g.add_argument("--model", help="prior weights: SD folder for --prior sd, train-prior folder for tiny")
    g.add_argument("--iters-first", type=int, help=f"M (default {d.iters_first}; --quick {quick['iters_first']})")
    g.add_argument("--iters-second", type=int, help=f"N (preset {describe('iters_second')}; --quick {quick['iters_second']})")
    g.add_argument("--lora-steps", type=int, help=f"LoRA steps (preset {describe('lora_steps')}; --quick {quick['lora_steps']})")
    g.add_argument("--resolution", type=int, help="render resolution of the optimisation (default: prior preset)")
    g.add_argument("--spp", type=int, default=d.spp)
    g.add_argument("--seed", type=int, default=d.seed, help="seed of Alg. 1 (default 0)")
    g.add_argument("--device", default=d.device, help="torch device (default: cuda for --prior sd when torch "
                   "finds a GPU, else cpu)")
    g.add_argument("--family-candidates", type=int, help=f"distance to the family: coarse samples per search "
                   f"(default {d.family_candidates}; --quick {quick.get('family_candidates', d.family_candidates)})")
    g.add_argument("--family-evals", type=int, help=f"distance to the family: Nelder-Mead evaluations per search "
                   f"(default 100 in 2D, 40 in 3D; --quick {quick.get('family_evals', 'the default')})")
    p.add_argument("--quick", action="store_true", help="reduced sizes: runs in a few minutes on a 2-core CPU")
    from apap_mi.batch import add_backend_arguments

    add_backend_arguments(p)  # --jobs, --ray, --retries, --cpus/--gpus/--memory: as `apap-mi batch`
    p.add_argument("--runs", type=Path, default=RUNS, help=f"root of the per-edit run folders (default {RUNS})")
    p.add_argument("--progress", action="store_true", help="progress bars of each optimisation")


def add_synth_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of the scripts that run APAP-Synth edits and score them: inputs, GIQA, where results go."""
    p.add_argument("--categories", nargs="+", help="APAP-Synth categories (default: all)")
    p.add_argument("--n-reference", type=int, help=f"family renders per category for GIQA (default {N_REFERENCE})")
    p.add_argument("--features", help="GIQA features: 'hog' (HOG + colour layout) or a TorchScript feature network "
                   "(default: EfficientNet-Lite0 pool features, ImageNet weights)")
    p.add_argument("--planar-vertices", type=int, default=3000, help="vertices of APAP-Synth 2D meshes (default 3000)")
    p.add_argument("--out", type=Path, default=RESULTS, help="where the tables and figures go")


def reference_count(args: argparse.Namespace, quick: dict) -> int:
    """GIQA reference renders per category: ``--n-reference``, else the --quick value, else N_REFERENCE."""
    return args.n_reference or (quick["n_reference"] if args.quick else N_REFERENCE)


def failure_lines(rows: list[dict]) -> str:
    """One Markdown list line per failed run (empty when none failed)."""
    return "\n".join(f"- {r['task']} / {r['key']}: {r.get('error')}" for r in rows if r.get("status") == "failed")


def batch_backend(args: argparse.Namespace):
    """Where the tasks run (:func:`apap_mi.batch.backend_from_args` of the flags), a bad flag as the scripts' errors."""
    from apap_mi.batch import backend_from_args
    from apap_mi.errors import UserError

    try:
        return backend_from_args(args)
    except UserError as exc:
        raise SystemExit(f"error: {exc}") from None


def settings_from_args(args: argparse.Namespace, quick: dict) -> RunSettings:
    """RunSettings from the flags: explicit flags win, then ``--quick``'s values, then the paper's defaults."""
    d = RunSettings()

    def pick(name: str):
        value = getattr(args, name)
        if value is None and args.quick:
            value = quick.get(name)
        return getattr(d, name) if value is None else value

    return RunSettings(prior=args.prior, model=args.model, iters_first=pick("iters_first"),
                       iters_second=pick("iters_second"), lora_steps=pick("lora_steps"), resolution=pick("resolution"),
                       spp=args.spp, seed=args.seed, device=args.device or default_device(args.prior),
                       family_candidates=pick("family_candidates"),
                       family_evals=pick("family_evals"))


# ----------------------------------------------------------------------------------------------
# Tasks: what is edited


@dataclass
class Instance:
    """One edit ready to run: the source, the edit and, where known, its plausible answer."""

    id: str
    dim: str
    source: object  # apap_mi.geometry.Mesh
    edit: object  # apap_mi.edit.Edit
    object_name: str
    target: object | None = None  # the intended shape build(θ'), in the source's frame
    category: str | None = None  # APAP-Synth family, for the distance to the family and the GIQA reference
    params: object | None = None  # θ (the family fit starts there)
    params_edited: object | None = None  # θ' (the family fit also starts there)
    info: dict = field(default_factory=dict)
    lora_dir: str | None = None  # the released LoRA of an APAP-Bench object (apap_mi.bench finds it)


@dataclass(frozen=True)
class SynthTask(BenchmarkEdit):
    """An APAP-Synth edit (:class:`apap_mi.synth.benchmark.BenchmarkEdit`) with the size of its 2D mesh."""

    planar_vertices: int = 3000
    """Vertices aimed at by the 2D side-view mesh (``PlanarConfig.n_vertices``)."""

    def load(self) -> Instance:
        from apap_mi.synth import PlanarConfig
        from apap_mi.synth.family import as_dict

        e = self.build(PlanarConfig(n_vertices=self.planar_vertices))
        return Instance(self.id, self.dim, e.source, e.to_edit(), e.source.object_name or self.category, e.target,
                        self.category, e.params, e.params_edited, {"kind": "apap-synth", "category": self.category, "seed": self.seed,
                                                  "edit": self.edit_name, "dim": self.dim, "theta": as_dict(e.params),
                                                  "theta_edited": as_dict(e.params_edited)})


@dataclass(frozen=True)
class BenchTask:
    """An APAP-Bench edit: ``<object>/mesh.obj`` with one keypoint folder."""

    mesh_path: str
    handles_file: str
    anchors_file: str
    object_name: str
    edit_id: str
    lora_dir: str | None = None
    """The object's LoRA checkpoint folder (``apap_mi.bench.BenchItem.lora_dir``), loaded by Alg. 1."""

    @property
    def id(self) -> str:
        return f"{Path(self.mesh_path).parent.name}_{self.edit_id}"

    def load(self) -> Instance:
        from apap_mi.edit import read_keypoints
        from apap_mi.geometry import load_mesh
        from apap_mi.synth import CATEGORIES, family

        mesh = load_mesh(self.mesh_path, object_name=self.object_name)
        edit = read_keypoints(self.handles_file, self.anchors_file, mesh)
        info = {"kind": "apap-bench", "mesh": self.mesh_path, "edit": self.edit_id, "object_name": self.object_name}
        target = category = params = params_edited = None
        # Folders written by `apap-mi synth` also carry the intended shape and the family.
        target_file = Path(self.handles_file).parent / "target.obj"
        meta_file = Path(self.mesh_path).parent / "metadata.json"
        meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        if target_file.is_file():
            target = load_mesh(target_file, normalise=False)
            target = target.with_vertices(mesh.normalization.to_unit(target.V))
            if mesh.is_planar:
                target.V[:, 2] = 0.0
        if meta.get("category") in CATEGORIES:
            category = meta["category"]
            fam = family(category)
            names = {f.name for f in dataclasses.fields(fam.params_type)}
            if isinstance(meta.get("theta"), dict) and set(meta["theta"]) == names:
                params = fam.params_type(**meta["theta"])
            edited = (meta.get("edits") or {}).get(self.edit_id, {}).get("theta_edited")
            if isinstance(edited, dict) and set(edited) == names:
                params_edited = fam.params_type(**edited)
        return Instance(self.id, "2d" if mesh.is_planar else "3d", mesh, edit, self.object_name, target, category,
                        params, params_edited, info, lora_dir=self.lora_dir)


@dataclass(frozen=True)
class FileTask:
    """A user's mesh file with an edit JSON (``apap-mi deform`` inputs)."""

    mesh_path: str
    edit_path: str
    object_name: str | None = None

    @property
    def id(self) -> str:
        return f"{Path(self.mesh_path).stem}_{Path(self.edit_path).stem}"

    def load(self) -> Instance:
        from apap_mi.edit import read_edit_json
        from apap_mi.geometry import load_mesh

        mesh = load_mesh(self.mesh_path, object_name=self.object_name)
        edit = read_edit_json(self.edit_path, mesh)
        return Instance(self.id, "2d" if mesh.is_planar else "3d", mesh, edit, mesh.object_name or mesh.name,
                        info={"kind": "file", "mesh": self.mesh_path, "edit": self.edit_path})


def synth_tasks(dim: str, n: int, categories=None, first_seed: int = BENCHMARK_SEED_START,
                planar_vertices: int = 3000) -> list[SynthTask]:
    """The edits of :func:`apap_mi.synth.benchmark.benchmark_edits`, their 2D meshes of ``planar_vertices``."""
    from apap_mi.synth.benchmark import benchmark_edits

    return [SynthTask(e.category, e.seed, e.edit_name, e.dim, planar_vertices)
            for e in benchmark_edits(dim, n, categories, first_seed)]


def bench_tasks(root, lora_root=None, limit: int | None = None) -> list[BenchTask]:
    """Every edit of an APAP-Bench folder (:func:`apap_mi.bench.load_bench`), in order; at most ``limit``."""
    from apap_mi.bench import load_bench

    out = []
    for item in load_bench(root, lora_root):
        for e in item.edits:
            out.append(BenchTask(str(item.mesh_path), str(e.handles_file), str(e.anchors_file), item.object_name, e.id,
                                 str(item.lora_dir) if item.lora_dir is not None else None))
    return out[:limit] if limit else out


# ----------------------------------------------------------------------------------------------
# Saving and loading an instance (so figures and tables never rebuild it)


def _mesh_arrays(prefix: str, mesh) -> dict:
    out = {f"{prefix}_V": mesh.V, f"{prefix}_F": mesh.F}
    for name in ("TC", "FTC", "texture", "colors"):
        value = getattr(mesh, name)
        if value is not None:
            out[f"{prefix}_{name}"] = value
    return out


def _mesh_from(z, prefix: str, name: str, object_name: str | None):
    from apap_mi.geometry import Mesh

    get = lambda k: z[f"{prefix}_{k}"] if f"{prefix}_{k}" in z else None  # noqa: E731
    return Mesh(V=z[f"{prefix}_V"], F=z[f"{prefix}_F"], TC=get("TC"), FTC=get("FTC"), texture=get("texture"),
                colors=get("colors"), name=name, object_name=object_name)


def save_instance(folder: Path, inst: Instance) -> None:
    from apap_mi.outputs import atomic_write_bytes, atomic_write_json

    arrays = {**_mesh_arrays("source", inst.source), "handle_ids": inst.edit.handle_ids,
              "handle_targets": inst.edit.handle_targets, "anchor_ids": inst.edit.anchor_ids,
              "anchor_targets": inst.edit.anchor_targets}
    if inst.target is not None:
        arrays.update(_mesh_arrays("target", inst.target))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(folder / "case.npz", buf.getvalue())
    from apap_mi.synth.family import as_dict

    atomic_write_json(folder / "case.json", {
        "id": inst.id, "dim": inst.dim, "object_name": inst.object_name, "category": inst.category,
        "params": as_dict(inst.params) if inst.params is not None else None,
        "params_edited": as_dict(inst.params_edited) if inst.params_edited is not None else None,
        "region_radius": inst.edit.region_radius,
        "vertices": len(inst.source.V), "faces": len(inst.source.F), "lora_dir": inst.lora_dir, **{"info": inst.info}})


def load_instance(folder: Path) -> Instance:
    from apap_mi.edit import Edit

    meta = json.loads((folder / "case.json").read_text())
    with np.load(folder / "case.npz") as z:
        z = dict(z)
    source = _mesh_from(z, "source", meta["id"], meta["object_name"])
    target = _mesh_from(z, "target", meta["id"] + "_target", meta["object_name"]) if "target_V" in z else None
    edit = Edit(z["handle_ids"], z["handle_targets"], z["anchor_ids"], z["anchor_targets"], meta["region_radius"])
    params = params_edited = None
    if meta["category"]:
        from apap_mi.synth import family

        P = family(meta["category"]).params_type
        params = P(**meta["params"]) if meta.get("params") else None
        params_edited = P(**meta["params_edited"]) if meta.get("params_edited") else None
    return Instance(meta["id"], meta["dim"], source, edit, meta["object_name"], target, meta["category"], params,
                    params_edited, meta["info"], lora_dir=meta.get("lora_dir"))  # cases saved before it had none


# ----------------------------------------------------------------------------------------------
# Metrics of one result


def family_starts(inst: Instance) -> list:
    """Where the searches of the distance to the family start: θ and θ', where known."""
    return [p for p in (inst.params, inst.params_edited) if p is not None]


def evaluate(inst: Instance, V: np.ndarray, fit) -> dict:
    """:func:`apap_mi.metrics.edit_metrics` of the result ``V`` (V, 3) of ``inst`` (normalised units)."""
    from apap_mi.metrics import edit_metrics

    return edit_metrics(inst.source, V, inst.edit, inst.target, inst.category, family_starts(inst), fit)


def save_giqa_renders(folder: Path, mesh, planar: bool) -> None:
    """``folder/giqa.npy``: the 8-bit renders that k-NN GIQA scores (:func:`apap_mi.metrics.giqa_renders`)."""
    from apap_mi.metrics import giqa_renders, to_8bit
    from apap_mi.outputs import atomic_write_bytes

    buf = io.BytesIO()
    np.save(buf, to_8bit(giqa_renders(mesh, planar)))
    atomic_write_bytes(folder / "giqa.npy", buf.getvalue())


# ----------------------------------------------------------------------------------------------
# Running one task


def method_dir(root: Path, task_id: str, method: str) -> Path:
    return root / task_id / method


def is_done(root: Path, task_id: str, method: str) -> bool:
    return (method_dir(root, task_id, method) / "metrics.json").is_file()


def stale_fields(root: Path, task_id: str, method: str, settings: RunSettings) -> dict:
    """Preset fields on which a finished Alg. 1 run differs from what ``method`` resolves to now:
    ``{field: (ran with, now)}``; empty when they agree, for ARAP, and for a run without ``report.json``.

    The run folders are keyed by the settings tag and the method key, not by the preset's values, so a
    changed preset row (``apap_mi.presets``) would otherwise reuse the runs made under the old one.
    """
    m = METHODS[method]
    report, case = method_dir(root, task_id, method) / "report.json", Path(root) / task_id / "case.json"
    if m.arap or not report.is_file() or not case.is_file():
        return {}
    ran = json.loads(report.read_text()).get("config") or {}
    config = settings.deform_config(m)
    values = config.preset_values(json.loads(case.read_text())["dim"])
    used = ("preset",) + (PRESET_FIELDS if config.runs_second_stage else FIRST_STAGE_FIELDS)
    now = {f: values[f] for f in used}
    # a field the report lacks came after the run, which ran with that field's default (the paper's)
    ran = {f: ran[f] if f in ran else FIELD_DEFAULTS.get(f) for f in now}
    return {f: (ran[f], v) for f, v in now.items() if v is not None and ran[f] is not None and ran[f] != v}


def set_aside_if_stale(root: Path, task_id: str, method: str, settings: RunSettings,
                       log: Callable[[str], None] = print) -> bool:
    """Move a finished run made under other preset values to ``<method>.stale`` (kept, replacing an older
    one) so that the batch runs it again; True if it did."""
    import shutil

    diff = stale_fields(root, task_id, method, settings)
    if not diff:
        return False
    out = method_dir(root, task_id, method)
    aside = out.with_name(out.name + ".stale")
    shutil.rmtree(aside, ignore_errors=True)
    out.rename(aside)
    log(f"[{task_id}] {method}: the preset changed since this run ("
        + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in diff.items()) + f"); it is kept in {aside.name} and run again")
    return True


def _run_arap(inst: Instance, out: Path) -> tuple[np.ndarray, dict]:
    """libigl ARAP (the paper's baseline) into ``out`` (deformed.obj, summary.png, report.json): (V, timing)."""
    from apap_mi.baselines import run_arap_to_folder

    result, report = run_arap_to_folder(inst.source, inst.edit, out, resolution=256)
    return result.V, {"seconds": {"total": report["seconds"]}}


def _run_deform(inst: Instance, method: Method, settings: RunSettings, out: Path,
                progress: bool) -> tuple[np.ndarray, dict]:
    """Alg. 1 into ``out`` (resuming a checkpoint, sharing the edit's LoRA): its vertices and timings."""
    import shutil

    from apap_mi.deform import DeformError, deform

    config = settings.deform_config(method, inst.object_name, inst.lora_dir)
    lora_cache = out.parent / "lora_cache"
    if config.lora and config.lora_dir is None and lora_cache.is_dir() and not (out / "lora").is_dir():
        # The LoRA depends only on the source's renders and the settings: train it once per edit.
        shutil.copytree(lora_cache, out / "lora")
    from apap_mi.fileio import is_complete

    resume = (out / "state.pt").is_file() and not is_complete(out)
    prior = oracle_prior(inst, config, settings, method.oracle_size) if method.oracle else None
    if method.exemplars is not None:
        from apap_mi.prior.exemplar import ExemplarPrior, read_exemplar_config

        folder = REPO / method.exemplars
        exemplar = read_exemplar_config(folder)
        if method.exemplar_neighbours is not None:
            exemplar = dataclasses.replace(exemplar, neighbours=method.exemplar_neighbours)
        prior = ExemplarPrior.load(folder, config=exemplar, object_name=inst.object_name, device=config.device)
    try:
        result = deform(inst.source, inst.edit, config, out_dir=out, resume=resume, progress=progress, prior=prior)
    except DeformError:
        if not resume:
            raise
        result = deform(inst.source, inst.edit, config, out_dir=out, resume=False, progress=progress, prior=prior)
    if config.lora and (out / "lora").is_dir() and not lora_cache.is_dir():
        shutil.copytree(out / "lora", lora_cache)
    report = json.loads((out / "report.json").read_text())
    info = {"seconds": {"total": sum(s["total"] for s in result.seconds.values()), **result.seconds},
            "final_L_h": result.history["L_h"][-1] if result.history["L_h"] else None,
            "lora": (report.get("lora") or {}).get("status")}
    return result.mesh.V, info


def oracle_prior(inst: Instance, config, settings: RunSettings, size: int | None = None):
    """The :class:`experiments.oracle.IntendedImagePrior` of an edit: renders of its intended shape with the
    SecondStage's settings (rig, look, spp, and the resolution the embedded prior of ``settings`` gets), scored
    at ``size`` px (None: that prior's working size)."""
    from apap_mi.prior.tiny import default_weights_dir, read_config
    from apap_mi.render import Renderer
    from experiments.oracle import IntendedImagePrior

    if inst.target is None or inst.dim != "2d":
        raise ValueError(f"{inst.id}: the ceiling needs a 2D edit with a known intended shape")
    prior_size = read_config(Path(settings.model) if settings.model else default_weights_dir()).image_size
    r = config.resolved(inst.source, inst.edit)
    size = size or prior_size  # deform renders at twice the prior's size, the preset's resolution being None
    renderer = Renderer(inst.target, views=r.rig, resolution=r.resolution or 2 * size, spp=r.spp, look=r.look,
                        variant=r.variant)
    return IntendedImagePrior(renderer, image_size=size, device=r.device)


def _run_method(inst: Instance, method: Method, settings: RunSettings, out: Path, progress: bool) -> dict:
    """Run one method on one instance into ``out``; returns its metrics (and writes metrics.json last)."""
    from apap_mi.outputs import atomic_write_bytes, atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if method.arap:
        V, info = _run_arap(inst, out)
    else:
        V, info = _run_deform(inst, method, settings, out, progress)
    info = {"method": method.key, "label": method.label, **info, "wall_seconds": time.perf_counter() - t0}
    buf = io.BytesIO()
    np.savez_compressed(buf, V=V)
    atomic_write_bytes(out / "result.npz", buf.getvalue())
    save_giqa_renders(out, inst.source.with_vertices(V), inst.dim == "2d")
    metrics = {**info, **evaluate(inst, V, settings.family_fit())}
    atomic_write_json(out / "metrics.json", metrics)
    (out / "state.pt").unlink(missing_ok=True)  # a finished run needs no checkpoint (3 MB for 10k faces)
    return metrics


def _reference_rows(inst: Instance, folder: Path, settings: RunSettings) -> None:
    """Metrics of the source itself and of the intended shape: what 'no edit' and 'the answer' score."""
    from apap_mi.metrics import edit_metrics
    from apap_mi.outputs import atomic_write_json

    entries = [("source", inst.source)]
    if inst.target is not None:
        entries.append(("intended", inst.target))
    for key, mesh in entries:
        out = folder / key
        if (out / "metrics.json").is_file():
            continue
        out.mkdir(parents=True, exist_ok=True)
        save_giqa_renders(out, mesh, inst.dim == "2d")
        m = {"method": key, "label": "Source (no edit)" if key == "source" else "Intended build(θ')"}
        if key == "source":
            m.update(evaluate(inst, inst.source.V, settings.family_fit()))
        else:  # the answer itself: no handle error, at distance 0 from itself; its distance to the family
            m.update(edit_metrics(mesh, mesh.V, category=inst.category, family_starts=family_starts(inst),
                                  fit=settings.family_fit()))
            m["chamfer_to_intended"] = 0.0
            if inst.dim == "2d":
                m["iou_distance_to_intended"] = 0.0
        atomic_write_json(out / "metrics.json", m)


def run_task(task, method_keys: list[str], settings: RunSettings, root: str, progress: bool = False,
             attempt: int = 1) -> dict:
    """Every method not yet done on one task; errors are recorded per method, never stop the batch.

    ``attempt``: which try of the task this is (a lost worker's task is tried again; finished methods are kept).
    """
    root = Path(root)
    folder = root / task.id
    todo = [k for k in method_keys if not is_done(root, task.id, k)]
    status = {"task": task.id, "ran": [], "failed": {}}
    if not todo and (folder / "source" / "metrics.json").is_file():
        return status
    folder.mkdir(parents=True, exist_ok=True)
    try:
        if (folder / "case.npz").is_file() and (folder / "case.json").is_file():
            inst = load_instance(folder)
        else:
            inst = task.load()
            save_instance(folder, inst)
        _reference_rows(inst, folder, settings)
    except Exception as exc:  # the edit itself cannot be built or read: every method fails with it
        message = f"{type(exc).__name__}: {exc}"
        for key in todo:
            out = method_dir(root, task.id, key)
            out.mkdir(parents=True, exist_ok=True)
            (out / "error.txt").write_text(traceback.format_exc())
            status["failed"][key] = message
        return status
    for key in todo:
        out = method_dir(root, task.id, key)
        try:
            _run_method(inst, METHODS[key], settings, out, progress)
            (out / "error.txt").unlink(missing_ok=True)
            status["ran"].append(key)
        except Exception as exc:  # keep going: the table reports the failure
            out.mkdir(parents=True, exist_ok=True)
            (out / "error.txt").write_text(traceback.format_exc())
            status["failed"][key] = f"{type(exc).__name__}: {exc}"
    return status


def run_batch(tasks: list, method_keys: list[str], settings: RunSettings, root: Path, jobs: int = 1,
              progress: bool = False, log: Callable[[str], None] = print, backend=None) -> list[dict]:
    """Run every (task, method) not done yet under ``root``: ``jobs`` tasks at a time here, or on ``backend``.

    ``backend``: an :class:`apap_mi.batch.Local` or :class:`apap_mi.batch.RayCluster` (default
    ``Local(jobs)``). Completed runs (a ``metrics.json``) are kept, so an interrupted batch resumes, unless
    made under other preset values than the method resolves to now (:func:`set_aside_if_stale`); a
    method that failed leaves ``error.txt`` and is tried again next time. Ray workers import this
    module from the repository (a path every node must see). Returns the statuses of the tasks run,
    in the order they ended.
    """
    from apap_mi.batch import Local, Task, execute
    from apap_mi.outputs import atomic_write_json

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    backend = backend or Local(jobs=jobs)
    atomic_write_json(root / "settings.json", settings.describe())
    for t in tasks:  # a run made under other preset values than the method's now is run again
        for k in method_keys:
            if is_done(root, t.id, k):
                set_aside_if_stale(root, t.id, k, settings, log)
    pending = [t for t in tasks if not all(is_done(root, t.id, k) for k in method_keys)
               or not (root / t.id / "source" / "metrics.json").is_file()]
    log(f"[experiments] {len(tasks) - len(pending)} of {len(tasks)} edits already done in {root}")
    inline = isinstance(backend, Local) and backend.jobs <= 1
    batch = [Task(t.id, run_task, (t, method_keys, settings, str(root), progress and inline)) for t in pending]
    by_id = {t.id: t for t in pending}
    statuses = []
    t0 = time.perf_counter()

    def ended(outcome) -> None:
        status = outcome.value if outcome.ok else _lost_task(by_id[outcome.name], method_keys, root, outcome.error)
        statuses.append(status)
        log(_status_line(status, len(statuses), len(pending), t0))

    execute(batch, backend, progress=False, desc="experiments", on_outcome=ended, code_paths=(str(REPO),))
    return statuses


def _lost_task(task, method_keys: list[str], root: Path, error: str) -> dict:
    """The status of a task whose every attempt was lost: its unfinished methods failed with ``error``."""
    status = {"task": task.id, "ran": [], "failed": {}}
    for key in method_keys:
        if not is_done(root, task.id, key):
            out = method_dir(root, task.id, key)
            out.mkdir(parents=True, exist_ok=True)
            (out / "error.txt").write_text(f"{error}\n")
            status["failed"][key] = error
    return status


def _status_line(status: dict, i: int, n: int, t0: float) -> str:
    failed = "".join(f"; {k} FAILED ({v})" for k, v in status["failed"].items())
    return f"[experiments] {i}/{n} {status['task']}: ran {', '.join(status['ran']) or 'nothing'}{failed} ({time.perf_counter() - t0:.0f} s)"


# ----------------------------------------------------------------------------------------------
# Collecting results, k-NN GIQA


def load_rows(root: Path, tasks: list, keys: list[str]) -> list[dict]:
    """One dict per (task, method) with the method's metrics.json, plus 'task', 'dim', 'category'."""
    rows = []
    for t in tasks:
        meta_file = root / t.id / "case.json"
        meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        for k in keys:
            d = root / t.id / k
            row = {"task": t.id, "key": k, "dim": meta.get("dim"), "category": meta.get("category"),
                   "object_name": meta.get("object_name")}
            if (d / "metrics.json").is_file():
                row.update(json.loads((d / "metrics.json").read_text()), status="ok")
            elif (d / "error.txt").is_file():
                row.update(status="failed", error=(d / "error.txt").read_text().strip().splitlines()[-1])
            else:
                row.update(status="missing")
            rows.append(row)
    return rows


def reference_features(category: str, dim: str, n: int, extractor, extractor_name: str, cache: Path) -> np.ndarray:
    """:func:`apap_mi.metrics.family_reference_features`, cached in ``cache`` (one file per extractor and size)."""
    from apap_mi.metrics import GIQA_RESOLUTION, family_reference_features

    path = cache / f"reference_{extractor_name}_{dim}_{category}_{n}_{GIQA_RESOLUTION}.npy"
    if path.is_file():
        return np.load(path)
    feats = family_reference_features(category, dim, n, extractor)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, feats)
    tmp.replace(path)
    return feats


def feature_extractor(path: str | None):
    """(extractor, name) of ``--features``: None, EfficientNet-Lite0 (:func:`apap_mi.metrics.default_features`);
    "hog", :func:`apap_mi.metrics.hog_features`; else the path of a TorchScript network (e.g. InceptionV3 pool)."""
    from apap_mi import metrics

    if path is None:
        return metrics.default_features, "effnet-lite0"
    if path == "hog":
        return metrics.hog_features, "hog"
    if not Path(path).is_file():
        raise SystemExit(f"error: --features {path}: no such file; give 'hog' or the path of a TorchScript network")
    net = metrics.TorchFeatures.from_torchscript(path)
    return net, "ts" + hashlib.sha1(Path(path).read_bytes()).hexdigest()[:8]


def add_giqa(rows: list[dict], root: Path, n_reference: int, extractor, extractor_name: str,
             reference_dir: Path | None = None) -> dict:
    """Fill row['giqa'] (:func:`apap_mi.metrics.giqa_of_shape` of the run's giqa.npy) for every finished row.

    The reference of a row is its category's family renders (reference seeds), or, with
    ``reference_dir``, the images in ``reference_dir/<object_name>/`` (else ``reference_dir`` itself).
    Returns a description of the references used.
    """
    from apap_mi.metrics import folder_reference_features, giqa_of_shape

    refs: dict[tuple, np.ndarray] = {}
    used = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        if reference_dir is not None:
            sub = reference_dir / str(row["object_name"])
            folder = sub if sub.is_dir() else reference_dir
            key = ("folder", str(folder))
            if key not in refs:
                try:
                    refs[key] = folder_reference_features(folder, extractor)
                except ValueError as exc:
                    raise SystemExit(f"error: {exc}") from None
                used[str(folder)] = int(refs[key].shape[1])
        elif row.get("category"):
            key = ("family", row["category"], row["dim"])
            if key not in refs:
                refs[key] = reference_features(row["category"], row["dim"], n_reference, extractor, extractor_name,
                                               root / "_giqa_reference")
                used[f"{row['category']} {row['dim']}"] = int(refs[key].shape[1])
        else:
            continue
        images = np.load(root / row["task"] / row["key"] / "giqa.npy")
        row["giqa"], row["giqa_views"] = giqa_of_shape(images, refs[key], extractor)
    return used


# ----------------------------------------------------------------------------------------------
# Tables


@dataclass(frozen=True)
class Column:
    key: str
    header: str
    fmt: str = "{:.4f}"


def summarise(rows: list[dict], keys: list[str], metrics: list[str]) -> list[dict]:
    """Per method: the mean and standard error of each metric over the edits where it finished."""
    out = []
    for k in keys:
        mine = [r for r in rows if r["key"] == k]
        ok = [r for r in mine if r.get("status") == "ok"]
        # a method's name comes from the registry (the one place for it), a reference row's from its metrics
        s = {"key": k, "label": METHODS[k].label if k in METHODS else (ok[0]["label"] if ok else k),
             "n": len(ok), "failed": sum(r.get("status") == "failed" for r in mine),
             "missing": sum(r.get("status") == "missing" for r in mine)}
        for m in metrics:
            vals = np.array([r[m] for r in ok if r.get(m) is not None and np.isfinite(r[m])], dtype=np.float64)
            s[m] = float(vals.mean()) if len(vals) else None
            s[m + "_sem"] = float(vals.std(ddof=1) / math.sqrt(len(vals))) if len(vals) > 1 else None
        out.append(s)
    return out


TIE = 1e-6
"""Differences below this count as ties in the per-edit comparisons of the APAP-Synth tables."""


def outcome(mine: float, other: float, higher_is_better: bool, tol: float = 0.0) -> int:
    """+1 where ``mine`` is better than ``other`` by more than ``tol``, -1 where worse, 0 (a tie) otherwise."""
    d = mine - other if higher_is_better else other - mine
    return 1 if d > tol else (-1 if d < -tol else 0)


def wins(rows: list[dict], ours: str, other: str, metric: str, higher_is_better: bool, tol: float = 0.0) -> dict:
    """On how many edits ``ours`` beats / ties / loses to ``other`` on ``metric`` (both finished)."""
    by = {}
    for r in rows:
        if r.get("status") == "ok" and r.get(metric) is not None:
            by.setdefault(r["task"], {})[r["key"]] = r[metric]
    signs = [outcome(v[ours], v[other], higher_is_better, tol) for v in by.values() if ours in v and other in v]
    better, tie, worse = signs.count(1), signs.count(0), signs.count(-1)
    return {"better": better, "tie": tie, "worse": worse, "n": better + tie + worse}


def _cell(row: dict, col: Column) -> str:
    v = row.get(col.key)
    if v is None:
        return "–"
    if isinstance(v, (int, np.integer)) and col.fmt == "{}":
        return str(v)
    if isinstance(v, str):
        return v
    text = col.fmt.format(v)
    sem = row.get(col.key + "_sem")
    return f"{text} ± {col.fmt.format(sem)}" if sem is not None else text


def markdown_table(rows: list[dict], columns: list[Column]) -> str:
    head = "| " + " | ".join(c.header for c in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_cell(r, c) for c in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


def write_csv(path: Path, rows: list[dict], columns: list[Column]) -> None:
    import csv

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([c.key for c in columns])
    for r in rows:
        w.writerow(["" if r.get(c.key) is None else r.get(c.key) for c in columns])
    from apap_mi.outputs import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue().encode())


def write_report(stem: Path, title: str, sections: list[tuple[str, str]], data: dict,
                 csv_rows: list[dict] | None = None, csv_columns: list[Column] | None = None) -> list[Path]:
    """``stem.md`` (title + sections of Markdown), ``stem.json`` (data) and ``stem.csv`` (one table)."""
    from apap_mi.outputs import atomic_write_bytes, atomic_write_json

    stem.parent.mkdir(parents=True, exist_ok=True)
    md = [f"# {title}", ""]
    for heading, text in sections:
        if heading:
            md += [f"## {heading}", ""]
        md += [text.rstrip(), ""]
    atomic_write_bytes(stem.with_suffix(".md"), "\n".join(md).encode())
    atomic_write_json(stem.with_suffix(".json"), data)
    written = [stem.with_suffix(".md"), stem.with_suffix(".json")]
    if csv_rows is not None:
        write_csv(stem.with_suffix(".csv"), csv_rows, csv_columns)
        written.append(stem.with_suffix(".csv"))
    return written


def output_stem(out: Path, name: str, quick: bool) -> Path:
    """``out/name``, or ``out/name_quick`` for a --quick run (so it never overwrites a full run's table)."""
    return out / (name + ("_quick" if quick else ""))


def add_from_json_argument(p: argparse.ArgumentParser) -> None:
    """``--from-json``: rewrite a stored table from its JSON instead of running (see :func:`stored_data`)."""
    p.add_argument("--from-json", type=Path, metavar="JSON",
                   help="rewrite the tables of a results JSON that this script wrote (from its stored rows) into "
                   "--out, running nothing; give the flags of the command that wrote it (--methods, --split, ...); "
                   "figures are not redrawn, those beside the JSON are linked")


def stored_data(path: Path, out: Path) -> tuple[dict, Path]:
    """(data, stem) of ``--from-json PATH``: the stored results, and ``out/<PATH's stem>`` to write them to."""
    if not path.is_file():
        raise SystemExit(f"error: no results JSON at {path}")
    return json.loads(path.read_text()), out / path.stem


def stored_figure(path: Path) -> Path | None:
    """The figure ``path`` beside a stored JSON, if it is there (a table links it by name)."""
    return path if path.is_file() else None


def stored_or_run(args, run) -> tuple[dict, Path, Path | None]:
    """(data, stem, figure): the stored results of ``--from-json`` with the figure beside them, or ``run(args)``."""
    if args.from_json:
        data, stem = stored_data(args.from_json, args.out)
        return data, stem, stored_figure(args.from_json.with_suffix(".png"))
    return run(args)


def print_written(written: list[Path], figure: Path | None, from_json) -> None:
    """The files a script wrote (a stored figure is only linked, not written again)."""
    print("[experiments] wrote " + ", ".join(str(p) for p in written + ([figure] if figure and not from_json else [])))


def write_md_json(args, run, table) -> int:
    """``run(args)`` (or ``--from-json``), then ``table(data)`` into STEM.md and the data into STEM.json; a
    figure that ``run`` drew is listed with them. Returns the exit status."""
    data, stem, figure = stored_or_run(args, run)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = [stem.with_suffix(".md"), stem.with_suffix(".json")]
    written[0].write_text(table(data))
    written[1].write_text(json.dumps(data, indent=1) + "\n")
    print_written(written, figure, args.from_json)
    return 0


def finished_pairs(rows: list[dict], ours: str = "ours", baseline: str = "arap") -> int:
    """Edits on which both ``ours`` and ``baseline`` finished (the user-study folders of a batch)."""
    done = lambda key: {r["task"] for r in rows if r["key"] == key and r.get("status") == "ok"}  # noqa: E731
    return len(done(ours) & done(baseline))


def machine() -> dict:
    import torch

    return {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform()}


def settings_text(described: dict, quick: bool) -> str:
    """The settings line of a table's notes, from :meth:`RunSettings.describe` (as stored in its JSON)."""
    d = described
    fmt = lambda v, default: default if v is None else str(v)  # noqa: E731
    of_preset = lambda name: describe(name, d["prior"], default_preset(d["prior"]))  # noqa: E731  (batches run it)
    return (f"prior `{d['prior']}` (weights {d['weights']}), M = {d['iters_first']}, "
            f"N = {fmt(d['iters_second'], of_preset('iters_second'))}, "
            f"LoRA steps = {fmt(d['lora_steps'], of_preset('lora_steps'))}, "
            f"render resolution = {fmt(d['resolution'], 'prior preset')}, spp = {d['spp']}, seed = {d['seed']}; "
            f"distance to the family: two searches (from θ and θ'), each {d['family_candidates']} samples + "
            f"{fmt(d['family_evals'], '100 (2D) / 40 (3D)')} Nelder-Mead evaluations"
            + (" (--quick)" if quick else ""))


# ----------------------------------------------------------------------------------------------
# Figures


def label_grid(cells: list[list[np.ndarray]], col_labels: list[str], row_labels: list[str] | None = None,
               pad: int = 4) -> np.ndarray:
    """Images (rows of equal-size (H, W, 3) arrays in [0, 1]) tiled with column and row labels."""
    from PIL import Image, ImageDraw

    h, w = cells[0][0].shape[:2]
    top, left = 18, (150 if row_labels else 0)
    ncol = max(len(r) for r in cells)
    H = top + len(cells) * (h + pad)
    W = left + ncol * (w + pad)
    canvas = Image.new("RGB", (W, H), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for j, name in enumerate(col_labels):
        draw.text((left + j * (w + pad) + 3, 3), name, fill=(0, 0, 0))
    for i, row in enumerate(cells):
        y = top + i * (h + pad)
        if row_labels:
            for k, line in enumerate(row_labels[i].split("\n")):
                draw.text((3, y + 4 + 12 * k), line, fill=(0, 0, 0))
        for j, img in enumerate(row):
            canvas.paste(Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)), (left + j * (w + pad), y))
    return np.asarray(canvas, dtype=np.float32) / 255.0


def save_png(path: Path, image: np.ndarray) -> Path:
    from apap_mi.outputs import atomic_write_bytes, png_bytes

    atomic_write_bytes(path, png_bytes(image))
    return path


FIGURE_VIEW_2D = (0.0, 0.0, 1.3)
"""Camera of 2D figure cells: the 2D rig's, stepped back so handles at the border and grown shapes stay in view."""
FIGURE_VIEW_3D = (1.05, 0.75, 1.25)
"""Camera of 3D figure cells: front-right and above, so depth edits show too."""


def figure_renderer(mesh, planar: bool, resolution: int):
    """The renderer of figure cells: unlit front view in 2D, shaded oblique view in 3D."""
    from apap_mi.render import Renderer

    return Renderer(mesh, views=[FIGURE_VIEW_2D if planar else FIGURE_VIEW_3D], resolution=resolution, spp=8,
                    look="unlit" if planar else "shaded")


def comparison_row(inst: Instance, results: list[np.ndarray | None], resolution: int, with_target: bool = True,
                   markers: bool = True) -> list[np.ndarray]:
    """Pictures of the source (handles at their start) and each result (handles moved), plus the intended shape.

    2D: the unlit front view of the 2D rig; 3D: one shaded view from :data:`FIGURE_VIEW_3D`. Markers as
    the paper's figures: handle red, anchor green, edit as a grey arrow. A missing result is a grey cell.
    """
    import torch

    from apap_mi.render import annotate

    planar = inst.dim == "2d"
    R = figure_renderer(inst.source, planar, resolution)
    hid, T_h, aid = inst.edit.handle_ids, inst.edit.handle_targets, inst.edit.anchor_ids

    def picture(renderer, V):
        with torch.no_grad():
            rgb, _ = renderer(torch.as_tensor(V, dtype=torch.float32), view=0, seed=0, background=(1.0, 1.0, 1.0),
                              need_mask=False)
        return rgb.numpy()

    cells = []
    for V in [inst.source.V] + list(results):
        if V is None:
            cells.append(np.full((resolution, resolution, 3), 0.85, np.float32))
            continue
        img = picture(R, V)
        if markers:
            img = annotate(img, R, 0, V[hid], T_h, V[aid])
        cells.append(img)
    if with_target and inst.target is not None:
        Rt = figure_renderer(inst.target, planar, resolution)
        cells.append(picture(Rt, inst.target.V))
    return cells


def comparison_figure(root: Path, tasks: list, methods: list[str], path: Path, resolution: int = 160) -> Path | None:
    """One row per finished task (source, each method, the intended shape where known) saved to ``path``."""
    cells, labels = [], []
    for t in tasks:
        if not (root / t.id / "case.npz").is_file():
            continue
        inst = load_instance(root / t.id)
        cells.append(comparison_row(inst, [load_result(root, t.id, k) for k in methods], resolution))
        labels.append(t.id.replace("_", "\n", 2))
    if not cells:
        return None
    cols = ["source"] + [METHODS[k].label for k in methods] + ["intended build(theta')"]
    return save_png(path, label_grid(cells, cols, labels))


def load_result(root: Path, task_id: str, key: str) -> np.ndarray | None:
    f = root / task_id / key / "result.npz"
    if not f.is_file():
        return None
    with np.load(f) as z:
        return z["V"]


def write_study_items(root: Path, tasks: list, out: Path, resolution: int = 256, ours: str = "ours",
                      baseline: str = "arap") -> int:
    """Folders for ``experiments/user_study.py``: source.png, apap.png, arap.png and markers.json per edit."""
    import torch

    from apap_mi.outputs import atomic_write_json

    n = 0
    for t in tasks:
        V_ours, V_base = load_result(root, t.id, ours), load_result(root, t.id, baseline)
        if V_ours is None or V_base is None:
            continue
        inst = load_instance(root / t.id)
        R = figure_renderer(inst.source, inst.dim == "2d", resolution)
        d = out / t.id
        d.mkdir(parents=True, exist_ok=True)
        for name, V in (("source", inst.source.V), ("apap", V_ours), ("arap", V_base)):
            with torch.no_grad():
                rgb, _ = R(torch.as_tensor(V, dtype=torch.float32), view=0, seed=0, background=(1.0, 1.0, 1.0),
                           need_mask=False)
            save_png(d / f"{name}.png", rgb.numpy())
        e = inst.edit
        atomic_write_json(d / "markers.json", {
            "handle": R.project(inst.source.V[e.handle_ids], 0).tolist(),
            "target": R.project(e.handle_targets, 0).tolist(),
            "anchor": R.project(inst.source.V[e.anchor_ids], 0).tolist()})
        n += 1
    return n
