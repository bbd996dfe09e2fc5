"""Defaults live once, in apap_mi.presets: the paper's values for SD, filled by resolved(), read by every layer."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from apap_mi.config import DeformConfig, field_docs
from apap_mi.presets import DEFAULT_PRESET, FIELDS, PRESET_NAMES, PRESETS, describe, preset
from conftest import grid_mesh, sphere_mesh

ROOT = Path(__file__).resolve().parents[1]


def test_stable_diffusion_presets_are_the_papers():
    """Supplementary Sec. B: M = 300; N = 700 (2D) / 1000 (3D); LoRA 60 / 200 steps; 512 px; region handles
    in 2D, region anchors always; and what the code did before presets had names: z kept in 2D, one front
    camera in 2D, 4 spp, LoRA over random backgrounds."""
    two, three = preset("sd", "2d", "paper"), preset("sd", "3d", "paper")
    assert (two.iters_first, two.iters_second, two.lora_steps, two.resolution, two.region_handles) == (300, 700, 60, 512, True)
    assert (three.iters_first, three.iters_second, three.lora_steps, three.resolution, three.region_handles) == (
        300, 1000, 200, 512, False)
    assert two.lr_second is None and two.sds_t_max is None and three.lr_second is None and three.sds_t_max is None
    for p, rig in ((two, "2d"), (three, "3d")):
        assert (p.region_anchors, p.keep_planar, p.rig, p.spp, p.lora_background) == (True, True, rig, 4, "random")


def test_official_code_preset_is_the_released_codes():
    """KAIST-Visual-AI-Group/APAP: n_iter 1300 with n_kp_iter 300 (so N = 1000) and max_train_steps 200 in both
    dimensions, no region growth, no planar constraint, the 3D config's four cameras at 1.5 for every mesh,
    LoRA images on white (render_mesh_360's bg_color), ss_scale 4 per side = 16 samples per pixel, 512 px."""
    for prior in ("sd", "tiny", "none"):
        for dim in ("2d", "3d"):
            p = preset(prior, dim, "official-code")
            assert (p.iters_first, p.iters_second, p.lora_steps) == (300, 1000, 200), (prior, dim)
            assert (p.region_handles, p.region_anchors, p.keep_planar) == (False, False, False), (prior, dim)
            assert (p.rig, p.spp, p.lora_background) == ("3d", 16, "white"), (prior, dim)
            assert p.lr_second is None and p.sds_t_max is None
    assert preset("sd", "2d", "official-code").resolution == 512
    assert "KAIST-Visual-AI-Group/APAP" in preset("sd", "2d", "official-code").source


def test_every_prior_has_a_default_preset_in_the_table():
    assert set(DEFAULT_PRESET) == {p for _, p, _ in PRESETS}
    assert PRESET_NAMES == ("paper", "embedded", "official-code")
    for prior, name in DEFAULT_PRESET.items():
        assert preset(prior, "2d") is PRESETS[(name, prior, "2d")]
    shared = {(n, p, d) for n in ("paper", "official-code") for p in DEFAULT_PRESET for d in ("2d", "3d")}
    embedded = {("embedded", p, d) for p in ("tiny", "exemplar") for d in ("2d", "3d")}  # the embedded priors' own
    assert set(PRESETS) == shared | embedded


def test_embedded_preset_is_the_papers_schedule_with_its_own_second_stage():
    """The embedded prior's default keeps the paper's schedule and regions and changes only the SecondStage
    fields chosen on validation edits; Stable Diffusion keeps the paper's SecondStage (none of them)."""
    assert DEFAULT_PRESET["tiny"] == "embedded" and DEFAULT_PRESET["sd"] == "paper"
    second = {"lr_second", "sds_t_max", "smooth_length", "trust_iou", "skip_unknown"}
    validated = {"2d": {"optimizer_second", "min_prior_gap",  # gate_validation.md: 8 validation 2D edits
                        "sds_variant"},  # validation_dds.md: the same 8
                 "3d": {"optimizer_second", "skip_second_stage", "sds_draws"}}  # validation_3d.md: 8 validation 3D edits
    for dim in ("2d", "3d"):
        ours, paper = PRESETS[("embedded", "tiny", dim)], PRESETS[("paper", "tiny", dim)]
        changed = {f for f in FIELDS if getattr(ours, f) != getattr(paper, f)}
        assert changed == second | validated[dim], dim
        # two (t, eps) draws with SDS (levers_validation.md), one with DDS in 2D (validation_dds_draws.md)
        assert ours.sds_draws == (1 if dim == "2d" else 2)
        assert ours.skip_second_stage == (dim == "3d") and ours.optimizer_second == "uniform_adam"
        sd = PRESETS[("paper", "sd", dim)]
        assert (sd.sds_draws, sd.smooth_length, sd.trust_iou, sd.lr_second, sd.sds_t_max, sd.skip_unknown) == (
            1, 0.0, 0.0, None, None, False)
        assert sd.sds_t_max_end == paper.sds_t_max_end == ours.sds_t_max_end == 0.0  # uniform t (the schedule: tried, mixed)
        assert sd.optimizer_second == paper.optimizer_second == "adam"  # the paper's update rule
        assert sd.min_prior_gap == paper.min_prior_gap == 0.0  # the paper always runs the SecondStage
        assert not sd.skip_second_stage and not paper.skip_second_stage
        assert sd.sds_variant == paper.sds_variant == "sds" and ours.sds_variant == ("dds" if dim == "2d" else "sds")
    with pytest.raises(Exception, match="no settings for --prior sd"):
        DeformConfig(prior="sd", preset="embedded").validate()


@pytest.mark.parametrize("name", ("paper", "official-code"))
def test_preset_flag_resolves_to_the_table(name):
    """``--preset NAME`` fills every preset field from the table's row (read from the table, not a copy of
    its numbers); the name is recorded in the resolved config, so report.json says which preset ran."""
    from apap_mi.cli import build_parser
    from apap_mi.commands.deform import config_from_args
    from apap_mi.edit import Edit

    mesh = grid_mesh(4)
    edit = Edit([0], mesh.V[[0]], [1], mesh.V[[1]])
    args = build_parser().parse_args(["deform", "m.obj", "--edit", "e.json", "--out", "o", "--prior", "sd",
                                      "--preset", name])
    cfg = config_from_args(args).resolved(mesh, edit)
    assert cfg.preset == name
    row = PRESETS[(name, "sd", "2d")]
    assert {f: getattr(cfg, f) for f in FIELDS} == {f: getattr(row, f) for f in FIELDS}
    other = next(n for n in ("paper", "official-code") if n != name)  # negative control: the rows do differ
    assert {f: getattr(cfg, f) for f in FIELDS} != {f: getattr(PRESETS[(other, "sd", "2d")], f) for f in FIELDS}
    assert DeformConfig(prior="sd").resolved(mesh, edit).preset == DEFAULT_PRESET["sd"]


def test_unknown_preset_name_is_a_config_error():
    from apap_mi.errors import ConfigError

    with pytest.raises(ConfigError, match="--preset must be one of 'paper', 'embedded', 'official-code'"):
        DeformConfig(preset="dreams").validate()


def test_every_preset_field_is_left_none_by_the_config():
    defaults = {f.name: f.default for f in dataclasses.fields(DeformConfig)}
    assert set(FIELDS) <= set(defaults)
    assert all(defaults[name] is None for name in FIELDS), {n: defaults[n] for n in FIELDS if defaults[n] is not None}


@pytest.mark.parametrize("preset_name, prior, dim", sorted(PRESETS))
def test_resolved_fills_from_the_preset(preset_name, prior, dim):
    mesh = grid_mesh(4) if dim == "2d" else sphere_mesh(1)
    from apap_mi.edit import Edit

    edit = Edit([0], mesh.V[[0]], [1], mesh.V[[1]])

    class Sized:
        image_size = 48

    cfg = DeformConfig(prior=prior, preset=preset_name).resolved(mesh, edit, prior=Sized())
    p = preset(prior, dim, preset_name)
    for name in FIELDS:
        expected = getattr(p, name)
        if name == "resolution" and expected is None:
            expected = 2 * Sized.image_size
        assert getattr(cfg, name) == expected, name
    # a value given by the user wins over the preset (negative control of the fill)
    assert DeformConfig(prior=prior, preset=preset_name, iters_second=7, region_handles=not p.region_handles).resolved(
        mesh, edit).iters_second == 7


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(KeyError, match="known priors"):
        preset("dalle", "2d")
    with pytest.raises(KeyError, match="official-code/sd/2d"):
        preset("sd", "2d", "dreams")


def test_describe_lists_values_per_dimension_and_preset():
    assert describe("iters_second", "sd", "paper") == "700 (2D) / 1000 (3D)"
    assert describe("iters_first") == "300"  # the same in every preset
    row = PRESETS[("official-code", "sd", "2d")]
    assert describe("iters_second", "sd") == f"700 (2D) / 1000 (3D) [official-code: {row.iters_second}]"
    assert describe("spp") == f"{PRESETS[('paper', 'sd', '2d')].spp} [official-code: {row.spp}]"


# Phrases that restate a preset's number as a default, e.g. "default 700", "700 for 2D", "60 / 200".
_NUMBERS = sorted({str(getattr(p, f)) for p in PRESETS.values() for f in ("iters_second", "lora_steps")})
_RESTATED = re.compile(
    r"(default|None\s*[:\-]>?|None:)[^\n\"']{0,30}\b(" + "|".join(_NUMBERS) + r")\b"
    r"|\b(" + "|".join(_NUMBERS) + r")\b\s*(\(2D\)|in 2D|for 2D|/ ?\d+)"
)


def _layer_files():
    files = sorted((ROOT / "apap_mi").rglob("*.py")) + sorted((ROOT / "experiments").glob("*.py"))
    return [f for f in files if f.name != "presets.py"]


def test_no_layer_restates_a_preset():
    found = []
    for path in _layer_files():
        for n, line in enumerate(path.read_text().splitlines(), start=1):
            if _RESTATED.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, "read these from apap_mi.presets instead:\n" + "\n".join(found)


def test_the_check_finds_a_restated_default():
    """Negative control: the pattern of the test above catches the phrasings that drifted before."""
    for line in ('help="N (default 700 for 2D, 1000 for 3D)"', '"""LoRA steps (None: 60 in 2D, 200 in 3D)."""',
                 "f\"N = {fmt(d['iters_second'], '700 (2D) / 1000 (3D)')}\""):
        assert _RESTATED.search(line), line
    assert not _RESTATED.search("N: SecondStage iterations of L_h + L_SDS; None -> from the preset.")


def test_every_deform_flag_has_help_and_no_default_of_its_own():
    from apap_mi.cli import build_parser

    parser = build_parser()
    deform = next(a for a in parser._actions if a.dest == "command").choices["deform"]
    config_fields = {f.name for f in dataclasses.fields(DeformConfig)}
    docs = field_docs(DeformConfig)
    seen = set()
    for action in deform._actions:
        if action.dest in config_fields and action.dest != "object_name":  # --object: its own help
            seen.add(action.dest)
            assert action.help and docs[action.dest].split()[0] in action.help.replace("turn off: ", ""), action.dest
            assert action.default is None, f"--{action.dest} restates a default: {action.default!r}"
    assert seen == config_fields - {"object_name"}  # --object sets object_name (mesh and edit group)


def test_every_row_that_skips_the_second_stage_names_a_stored_measurement():
    """The warning of a skipped SecondStage names the measurement behind the skip; it must exist."""
    from apap_mi.presets import SKIP_EVIDENCE

    repo = Path(__file__).resolve().parents[1]
    skipping = {prior for (_, prior, _), row in PRESETS.items() if row.skip_second_stage}
    assert skipping == {"tiny"} and skipping <= set(SKIP_EVIDENCE)
    for prior in skipping:
        assert (repo / SKIP_EVIDENCE[prior]).is_file(), SKIP_EVIDENCE[prior]


def test_exemplar_rows_structure_terms():
    """The default prior's 3D row runs the SecondStage with the ground contact and symmetry and no SDS
    (validation_sym_fast_3d.md, validation_sym_b_3d.md), its 2D row SDS with the ground contact (validation_sym_2d.md);
    every other row keeps the paper's: SDS at weight 1, neither term."""
    three = PRESETS[("embedded", "exemplar", "3d")]
    assert (three.w_sds, three.w_contact, three.w_symmetry, three.skip_second_stage) == (0.0, 1.0, 10.0, False)
    assert (three.sds_variant, three.sds_frame, three.sds_draws) == ("sds", "shape", 1)  # what --w-sds 1 adds
    two = PRESETS[("embedded", "exemplar", "2d")]  # validation_sym_2d.md: SDS with the ground contact
    assert (two.w_sds, two.w_contact, two.w_symmetry, two.skip_second_stage) == (1.0, 1.0, 0.0, False)
    for key, row in PRESETS.items():
        if key not in {("embedded", "exemplar", "3d"), ("embedded", "exemplar", "2d")}:
            assert (row.w_sds, row.w_contact, row.w_symmetry) == (1.0, 0.0, 0.0), key
