"""Defaults of Alg. 1 per (preset, prior, dimension): the one table that every layer reads.

:class:`apap_mi.config.DeformConfig` leaves these fields ``None``; ``DeformConfig.resolved`` fills them
from :data:`PRESETS`, and the command line, ``apap-mi demo`` and the experiment scripts print them from
here (``describe``). Two named presets exist because the paper and the released code disagree:

- ``paper``: the supplementary's settings (Sec. B: M = 300, N = 700 in 2D and 1000 in 3D, LoRA 60 / 200
  steps, 512 px renders, region handles in 2D only, region anchors always, one front camera in 2D);
- ``embedded``: the embedded prior's own SecondStage (its default; chosen on validation edits, see the
  rows' ``source``): the paper's schedule with a capped timestep range, a smaller step, averaged SDS
  draws, Large Steps smoothing and a trust region for objects it does not know; in 3D it runs no
  SecondStage unless asked for, since there it did not improve on L_h alone;
- ``official-code``: what the released code (KAIST-Visual-AI-Group/APAP) runs: N = 1000 and 200 LoRA
  steps in both dimensions, no region growth, z left free in 2D, LoRA images on white backgrounds, 4x4
  supersampling, and the four-view rig for 2D meshes too (its 2D batch script runs the 3D config).

:data:`DEFAULT_PRESET` names the preset a prior gets when none is asked for. The embedded prior's rows
keep each preset's schedule at its own working size; a setting tuned for it belongs here, with the
experiment that chose it named in ``source``.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, fields

DIMS = ("2d", "3d")
RIGS = ("2d", "2d_far", "3d")
"""Camera rigs (``apap_mi.render.cameras.RIGS``): one front camera at distance 1 (or at 1.5, with room
around a 2D mesh), or four at 1.5."""
LORA_BACKGROUNDS = ("random", "white")
"""Backgrounds of the LoRA training images: a random colour per image and step, or white."""
LORA_SCOPES = ("attention", "attention+resnets")
"""Which layers of the prior's UNet the instance LoRA adapts: the attention projections (the paper's and
the released script's), or those and the two convolutions of every ResNet block
(``apap_mi.prior.lora.SCOPE_TARGETS``)."""


@dataclass(frozen=True)
class Preset:
    """The defaults of one (preset, prior, dimension)."""

    iters_first: int
    """M: FirstStage iterations of L_h."""
    iters_second: int
    """N: SecondStage iterations of L_h + L_SDS."""
    lora_steps: int
    """Steps of the instance adaptation (LoRA)."""
    resolution: int | None
    """Render resolution; None -> twice the loaded prior's working size (``prior.image_size``)."""
    region_handles: bool
    """Grow handles into regions of radius r."""
    region_anchors: bool
    """Grow anchors into regions of radius r."""
    keep_planar: bool
    """Keep a 2D mesh in its plane (z = 0) during the optimisation; False: z is free, as in 3D."""
    rig: str
    """Camera rig of the renders the prior sees and the LoRA trains on (one of :data:`RIGS`)."""
    spp: int
    """Samples per pixel of the differentiable renders (box-filtered anti-aliasing)."""
    lora_background: str
    """Background of the LoRA training images (one of :data:`LORA_BACKGROUNDS`)."""
    lr_second: float | None = None
    """Adam learning rate of the SecondStage; None -> ``lr``."""
    sds_t_max: float | None = None
    """Upper end of the SDS timestep range; None -> the prior's own."""
    lora_scope: str = "attention"
    """Layers the instance LoRA adapts (one of :data:`LORA_SCOPES`; the paper: 'attention')."""
    sds_t_max_end: float = 0.0
    """Upper end of the SDS timestep range at the SecondStage's end, falling linearly from ``sds_t_max``
    (the paper: 0, no schedule: uniform t)."""
    sds_draws: int = 1
    """(t, eps) draws averaged per SDS gradient (the paper: 1)."""
    sds_denoise_steps: int = 1
    """k: DDIM steps of the prior's denoising that the SDS gradient scores a render against (the paper: 1, the
    one-step prediction of Eqn. 6; ``apap_mi.prior.base.SDSConfig.denoise_steps``)."""
    sds_variant: str = "sds"
    """Score distillation of the SecondStage (one of ``apap_mi.options.SDS_VARIANTS``; the paper: 'sds')."""
    sds_frame: str = "source"
    """Framing of the renders the prior scores (one of ``apap_mi.options.SDS_FRAMES``; the paper: 'source')."""
    smooth_length: float = 0.0
    """Large Steps smoothing length of the SecondStage gradient of J (the paper: 0, plain Adam)."""
    optimizer_second: str = "adam"
    """Update rule of the SecondStage on J (one of ``apap_mi.options.OPTIMIZERS``; the paper: Adam)."""
    min_prior_gap: float = 0.0
    """Run the SecondStage only where the prior finds the L_h result this much less plausible than the
    source (relative denoising error; the paper: 0, always)."""
    trust_iou: float = 0.0
    """Trust region of the SecondStage around the L_h result, as a silhouette IoU (the paper: 0, none)."""
    skip_unknown: bool = False
    """Skip the SecondStage for objects the prior has no model of (the paper: run it)."""
    w_sds: float = 1.0
    """Weight of L_SDS in the SecondStage (the paper: 1); 0: the SecondStage's other terms alone, no render."""
    w_contact: float = 0.0
    """Weight of the ground-contact term L_c of the SecondStage (``apap_mi.geometry.contact``; the paper: 0, none)."""
    w_symmetry: float = 0.0
    """Weight of the SecondStage's term that keeps the source's mirror planes (the paper: 0, none)."""
    skip_second_stage: bool = False
    """Skip the SecondStage on every object, with a warning: on this dimension's validation edits the
    prior's SDS term moved results away from the intended shapes, where L_h alone did not (the paper: run it)."""
    source: str = "paper, supplementary Sec. B"
    """Where the numbers come from."""


_OFFICIAL = "KAIST-Visual-AI-Group/APAP @ e7ed884"
_OFFICIAL_SOURCE = (
    f"{_OFFICIAL}: configs/deform_meshes/pipeline/sd_configs.py (n_iter 1300 incl. n_kp_iter 300, 512 px, "
    "cam_locs, z free: no planar constraint in src/geometry/poisson_system.py); scripts/exp/batch/"
    "batch_deform_meshes.py (passes no pipe config, so scripts/exp/deform_meshes.py runs its default "
    "StableDiffusion3DPipeConfig for 2D meshes too; no region growth, every listed keypoint used as is; "
    "render(..., ss_scale=4.0)); scripts/lora/batch_train_dreambooth_lora.py (max_train_steps 200); "
    "scripts/exp/render_mesh.py + src/utils/vis_utils.py render_mesh_360 (LoRA images: 4 views at 1.5, "
    "bg_color ones)"
)

_PAPER = dict(iters_first=300, region_anchors=True, keep_planar=True, spp=4, lora_background="random")
_PAPER_2D = dict(_PAPER, iters_second=700, lora_steps=60, region_handles=True, rig="2d")
_PAPER_3D = dict(_PAPER, iters_second=1000, lora_steps=200, region_handles=False, rig="3d")
# n_iter - n_kp_iter = 1000 in both dimensions; ss_scale 4 per side = 16 samples per pixel
_OFFICIAL_ALL = dict(iters_first=300, iters_second=1000, lora_steps=200, region_handles=False, region_anchors=False,
                     keep_planar=False, rig="3d", spp=16, lora_background="white")

_TINY = "paper's schedule; renders at twice the model's size"
_TINY_OFFICIAL = "the released code's schedule (see the sd rows); renders at twice the model's size"
# The embedded prior's own SecondStage: it refines the L_h result instead of replacing it. SDS timesteps
# capped at t_max 0.5 and lr 3e-4 (experiments/results/sds_strength.md), two (t, eps) draws per gradient
# and Large Steps smoothing of grad J (levers_validation.md). On objects it has no category for it makes
# results less like the source by an independent measure even inside the trust region (outside_family.md),
# so it skips them: the result is the L_h one; --no-skip-unknown runs it there, held back by the trust region.
_EMBEDDED = dict(sds_t_max=0.5, lr_second=3e-4, sds_draws=2, smooth_length=0.05, trust_iou=0.9, skip_unknown=True)
# In 2D, Large Steps' uniform Adam (one step normaliser for all of J: weakly pushed faces move less) at
# lr 1e-3, and the gate: no SecondStage where the prior finds the L_h result within 10% as plausible as
# the source (gate_validation.md: 8 validation 2D edits). Set again under DDS on 24 validation edits with two
# seeds (gate_threshold.md): 0.1 ties 0.05 and 0.075 for the most wins minus losses against L_h only, and stays.
# Since then, in 2D, the delta denoising score against the source's renders in place of SDS (validation_dds.md:
# on the same 8 edits as many wins against L_h only as SDS, 3 + 5 by Chamfer and family distance against 4 + 4,
# no loss by the family distance, and the better means of family distance, 1 - IoU and GIQA; SDS kept the
# better mean Chamfer).
# With DDS, one (t, eps) draw per gradient: DDS has far less variance than SDS, and on the same 8 edits one draw
# won as often or more against L_h only (4 + 5 by Chamfer and family distance, 1 loss, against 3 + 5 and 2 losses
# for two draws; validation_dds_draws.md) with half the denoiser's batch (the 2D time bar).
_EMBEDDED_2D = dict(_EMBEDDED, optimizer_second="uniform_adam", lr_second=1e-3, min_prior_gap=0.1, sds_variant="dds",
                    sds_draws=1)
# In 3D, no SecondStage unless asked for (--no-skip-second-stage): on 8 validation 3D edits L_h alone was
# closer to the intended shape than the SecondStage on 6 of them, and on 5 of the 8 any fraction of the
# SecondStage's change took the shape farther away (validation_3d.md), so it is not a matter of step size.
# Where it is asked for, uniform Adam at lr 1e-3, closer than Adam on 7 of the 8; no gate (the gap did not
# tell the edits it helped from those it harmed: gate_signals_3d.md).
_EMBEDDED_3D = dict(_EMBEDDED, optimizer_second="uniform_adam", lr_second=1e-3, skip_second_stage=True)
_EMBEDDED_SOURCE = ("paper's schedule; SecondStage chosen on APAP-Synth validation edits (experiments/results/"
                    "sds_strength.md, levers_validation.md, gate_validation.md, validation_dds.md, validation_3d.md); trust "
                    "region: the IoU bar of outside_family.md")

# The exemplar prior's SecondStage in 2D: the embedded DDPM's (uniform Adam at lr 1e-3, t <= 0.5, smoothing, the skip
# for unknown objects and the trust region) with the paper's SDS (one draw) in place of DDS, each render framed in the
# deformed shape's own unit box as the exemplars are, and no gate (its threshold was set for the DDPM's denoising error,
# and the exemplar prior's gap is large on every edit: gate_exemplar_sds.md). On 12 validation edits with the shipped
# set's local Gaussian of 16 neighbours: better than L_h only on 8 by Chamfer and 10 by the family distance
# (validation_exemplar_k16.md; t <= 0.25 tied it on the sum, 7 + 11, and t 0.5 stayed: validation_exemplar_k16_t025.md).
# Since then, the ground contact beside it (w_contact 1): on the same 12 validation edits better than L_h only on 7 by
# Chamfer and 12 by the family distance (validation_sym_2d.md: the preset without it 8 + 10), with better means of
# Chamfer and GIQA. With the mirror symmetry too (w 10, the 3D row's) it won 8 + 12, but the handles gave way: a mean
# handle error of 0.0081 against 0.0028, and on the demo's table 0.057, its top levelled short of the handle.
_EXEMPLAR_2D = dict(_EMBEDDED_2D, min_prior_gap=0.0, sds_variant="sds", sds_draws=1, sds_frame="shape", w_contact=1.0)
# In 3D the exemplar prior scores each render against the exemplars of the 3D rig's four views (the shipped set has
# both rigs; ExemplarPrior.for_rig); its SDS step is the 2D one: one draw, framed. Alone, on 8 validation 3D edits it
# brought every result closer to the family than L_h alone (8 of 8) but farther from the intended shape on 5 of 8
# (validation_exemplar_3d.md). With the ground contact (w_contact 1) and the source's mirror planes (w_symmetry 10:
# 1 and 100 did worse, validation_sym_fast_3d.md) the SecondStage is closer than L_h alone to the intended shape on 6
# of 8 and to the family on 8 of 8, with the SDS term or without it (validation_sym_b_3d.md; with it: better means of
# family distance and GIQA, a worse one of Chamfer, five times the time). So the 3D row runs the SecondStage with those
# two terms and w_sds 0 (no render); --w-sds 1 adds the prior's SDS.
_EXEMPLAR_3D = dict(_EMBEDDED_3D, sds_variant="sds", sds_draws=1, sds_frame="shape", skip_second_stage=False, w_sds=0.0,
                    w_contact=1.0, w_symmetry=10.0)
_EXEMPLAR_SOURCE = ("the embedded preset's SecondStage with SDS and framing, chosen on APAP-Synth validation edits with "
                    "the exemplar prior (experiments/results/validation_exemplar_k16.md, with the ground contact: "
                    "validation_sym_2d.md; in 3D, the ground contact and symmetry without SDS: validation_sym_fast_3d.md, "
                    "validation_sym_b_3d.md)")

PRESETS: dict[tuple[str, str, str], Preset] = {
    ("paper", "sd", "2d"): Preset(resolution=512, **_PAPER_2D),
    ("paper", "sd", "3d"): Preset(resolution=512, **_PAPER_3D),
    # a 48 px model gets 96 px renders, resized down with antialiasing (a CPU preset)
    ("paper", "tiny", "2d"): Preset(resolution=None, source=_TINY, **_PAPER_2D),
    ("paper", "tiny", "3d"): Preset(resolution=None, source=_TINY, **_PAPER_3D),
    ("embedded", "tiny", "2d"): Preset(resolution=None, source=_EMBEDDED_SOURCE, **_EMBEDDED_2D, **_PAPER_2D),
    ("embedded", "tiny", "3d"): Preset(resolution=None, source=_EMBEDDED_SOURCE, **_EMBEDDED_3D, **_PAPER_3D),
    # the exemplar prior (32 px) gets 64 px renders; its own SecondStage: see _EXEMPLAR_2D
    ("paper", "exemplar", "2d"): Preset(resolution=None, source=_TINY, **_PAPER_2D),
    ("paper", "exemplar", "3d"): Preset(resolution=None, source=_TINY, **_PAPER_3D),
    ("embedded", "exemplar", "2d"): Preset(resolution=None, source=_EXEMPLAR_SOURCE, **_EXEMPLAR_2D, **_PAPER_2D),
    ("embedded", "exemplar", "3d"): Preset(resolution=None, source=_EXEMPLAR_SOURCE, **_EXEMPLAR_3D, **_PAPER_3D),
    # L_h only: no prior, no SecondStage; 256 px pictures
    ("paper", "none", "2d"): Preset(resolution=256, source="paper's FirstStage", **_PAPER_2D),
    ("paper", "none", "3d"): Preset(resolution=256, source="paper's FirstStage", **_PAPER_3D),
    ("official-code", "sd", "2d"): Preset(resolution=512, source=_OFFICIAL_SOURCE, **_OFFICIAL_ALL),
    ("official-code", "sd", "3d"): Preset(resolution=512, source=_OFFICIAL_SOURCE, **_OFFICIAL_ALL),
    ("official-code", "tiny", "2d"): Preset(resolution=None, source=_TINY_OFFICIAL, **_OFFICIAL_ALL),
    ("official-code", "tiny", "3d"): Preset(resolution=None, source=_TINY_OFFICIAL, **_OFFICIAL_ALL),
    ("official-code", "exemplar", "2d"): Preset(resolution=None, source=_TINY_OFFICIAL, **_OFFICIAL_ALL),
    ("official-code", "exemplar", "3d"): Preset(resolution=None, source=_TINY_OFFICIAL, **_OFFICIAL_ALL),
    ("official-code", "none", "2d"): Preset(resolution=256, source="the released code's FirstStage", **_OFFICIAL_ALL),
    ("official-code", "none", "3d"): Preset(resolution=256, source="the released code's FirstStage", **_OFFICIAL_ALL),
}
"""(preset name, prior, dim) -> :class:`Preset`."""

PRESET_NAMES = tuple(dict.fromkeys(name for name, _, _ in PRESETS))
"""The named presets, in the table's order."""

DEFAULT_PRESET: dict[str, str] = {"sd": "paper", "tiny": "embedded", "exemplar": "embedded", "none": "paper"}
"""prior -> the preset it gets when ``DeformConfig.preset`` is None (the only place that names it)."""

SKIP_EVIDENCE: dict[str, str] = {"tiny": "experiments/results/validation_3d.md"}
"""prior -> the measurement behind its rows' ``skip_second_stage`` (named in the warning a skipped run gives)."""

FIELDS = tuple(f.name for f in fields(Preset) if f.name != "source")
"""The DeformConfig fields that a preset fills (each ``None`` in DeformConfig by default)."""
FIELD_DEFAULTS = {f.name: f.default for f in fields(Preset) if f.name != "source" and f.default is not MISSING}
"""The value a preset field has where a row does not set it: the paper's, and what runs made before the
field existed ran with (``experiments.common.stale_fields`` reads it for their reports)."""

FIRST_STAGE_FIELDS = ("iters_first", "region_handles", "region_anchors", "keep_planar")
"""The preset fields that a run without a SecondStage (L_h only) depends on; the others shape the SecondStage."""


def preset(prior: str, dim: str, name: str | None = None) -> Preset:
    """The defaults for ``prior`` ('sd', 'tiny', 'exemplar', 'none') in ``dim`` ('2d', '3d') of preset ``name``
    (None: the prior's :data:`DEFAULT_PRESET`)."""
    name = default_preset(prior) if name is None else name
    try:
        return PRESETS[(name, prior, dim)]
    except KeyError:
        known = ", ".join(f"{n}/{p}/{d}" for n, p, d in PRESETS)
        raise KeyError(f"no preset {name!r} for prior {prior!r} in {dim!r}; known: {known}") from None


def names_for(prior: str) -> tuple[str, ...]:
    """The preset names that have rows for ``prior`` (``embedded`` is the embedded prior's alone)."""
    return tuple(n for n in PRESET_NAMES if (n, prior, DIMS[0]) in PRESETS)


def default_preset(prior: str) -> str:
    """The preset name ``prior`` gets when none is asked for."""
    try:
        return DEFAULT_PRESET[prior]
    except KeyError:
        raise KeyError(f"no default preset for prior {prior!r}; known priors: {sorted(DEFAULT_PRESET)}") from None


def describe(name: str, prior: str | None = None, preset_name: str | None = None) -> str:
    """A field's preset values in words, for help texts: e.g. '700 (2D) / 1000 (3D)'.

    ``preset_name`` None describes the default preset of each prior and then, in brackets, every other
    preset whose values differ (e.g. '700 (2D) / 1000 (3D) [official-code: 1000]'). With ``prior``
    None, values that differ between priors are listed per prior.
    """
    priors = [prior] if prior else sorted(DEFAULT_PRESET)

    def per_dim(n: str, p: str) -> str:
        values = [getattr(PRESETS[(n, p, d)], name) for d in DIMS]
        shown = ["twice the prior's size" if v is None and name == "resolution" else
                 ("the prior's own" if v is None and name == "sds_t_max" else ("--lr" if v is None else str(v)))
                 for v in values]
        return shown[0] if shown[0] == shown[1] else f"{shown[0]} (2D) / {shown[1]} (3D)"

    def over_priors(names: dict[str, str]) -> str:
        texts = {p: per_dim(names[p], p) for p in priors if names[p] in names_for(p)}
        if len(set(texts.values())) == 1:
            return next(iter(texts.values()))
        return "; ".join(f"{t} with {p}" for p, t in texts.items())

    if preset_name is not None:
        return over_priors({p: preset_name for p in priors})
    main = over_priors({p: default_preset(p) for p in priors})
    others = [(n, over_priors({p: n for p in priors})) for n in PRESET_NAMES
              if any(n != default_preset(p) and n in names_for(p) for p in priors)]
    others = [f"{n}: {text}" for n, text in others if text != main]
    return main + (f" [{', '.join(others)}]" if others else "")
