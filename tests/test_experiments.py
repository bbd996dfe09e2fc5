"""The experiment scripts end to end on tiny sizes, and the shared batch runner, metrics and tables.

The scripts run through their ``main(argv)`` with ``--quick`` plus smaller overrides (a few iterations,
400-vertex 2D meshes, 32 px renders) and an untrained embedded prior of the shipped architecture's
kind saved to a folder (``--model``), so the SDS path, LoRA and every output file are exercised; the
numbers themselves mean nothing here. Runs share one folder, as the scripts share runs with equal
settings, so later scripts reuse earlier runs (and test that reuse).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from experiments import common  # noqa: E402

TINY = ["--iters-first", "4", "--iters-second", "2", "--lora-steps", "1", "--resolution", "32", "--spp", "1",
        "--n-reference", "12", "--features", "hog", "--family-candidates", "3", "--family-evals", "5"]
"""Overrides of --quick that keep each Alg. 1 run to a second or two (these tests are of the plumbing: the
GIQA features are the cheap HOG option; tests/test_perceptual.py tests the default network)."""


def without(flags: list[str], *names: str) -> list[str]:
    """``flags`` less each ``--name VALUE`` pair in ``names`` (for scripts that do not take them)."""
    out, skip = [], False
    for f in flags:
        if skip:
            skip = False
        elif f in names:
            skip = True
        else:
            out.append(f)
    return out


def script(name: str):
    """The experiment script ``experiments/<name>.py`` as a module (its main(argv) is the command)."""
    spec = importlib.util.spec_from_file_location(f"exp_{name}", REPO / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def prior_dir(tmp_path_factory):
    """An untrained embedded prior over every APAP-Synth category, small enough for tests, as a weights folder."""
    from apap_mi.prior.tiny import TinyPrior, TinyPriorConfig
    from apap_mi.synth import CATEGORIES

    d = tmp_path_factory.mktemp("tiny_prior")
    cfg = TinyPriorConfig(categories=CATEGORIES, image_size=16, block_out_channels=(8, 16), norm_num_groups=4,
                          attention_head_dim=8)
    TinyPrior.from_config(cfg, seed=0).save(d)
    return d


@pytest.fixture(scope="module")
def shared(tmp_path_factory, prior_dir):
    """Run and output folders shared by the script tests, and the flags every script gets."""
    runs, out = tmp_path_factory.mktemp("runs"), tmp_path_factory.mktemp("results")
    flags = ["--quick", "--prior", "tiny", "--model", str(prior_dir), "--runs", str(runs), "--out", str(out), *TINY]
    return runs, out, flags


# ----------------------------------------------------------------------------------------------
# Shared pieces


def test_synth_tasks_are_the_benchmark_edits():
    from apap_mi.synth.benchmark import VALIDATION_SEED_START, benchmark_edits

    tasks = common.synth_tasks("2d", 4, planar_vertices=500)
    assert [(t.category, t.seed, t.edit_name, t.dim) for t in tasks] == \
        [(e.category, e.seed, e.edit_name, e.dim) for e in benchmark_edits("2d", 4)]
    assert [t.id for t in tasks] == [e.id for e in benchmark_edits("2d", 4)] and {t.planar_vertices for t in tasks} == {500}
    assert common.synth_tasks("3d", 1, first_seed=VALIDATION_SEED_START)[0].seed == VALIDATION_SEED_START


def test_summary_wins_and_tables(tmp_path):
    rows = [{"task": f"e{i}", "key": k, "status": "ok", "label": k, "m": v}
            for i, (a, b) in enumerate([(1.0, 2.0), (3.0, 3.0), (5.0, 4.0), (2.0, 6.0)])
            for k, v in (("ours", a), ("arap", b))]
    rows.append({"task": "e4", "key": "ours", "status": "failed", "error": "boom"})
    rows.append({"task": "e0", "key": "reference", "status": "ok", "label": "Reference row", "m": 0.0})
    s = {r["key"]: r for r in common.summarise(rows, ["ours", "arap", "reference"], ["m"])}
    assert s["ours"]["label"] == common.METHODS["ours"].label and s["reference"]["label"] == "Reference row"
    del s["reference"]
    vals = np.array([1.0, 3.0, 5.0, 2.0])
    assert s["ours"]["n"] == 4 and s["ours"]["failed"] == 1
    assert s["ours"]["m"] == pytest.approx(vals.mean())
    assert s["ours"]["m_sem"] == pytest.approx(vals.std(ddof=1) / 2.0)
    assert common.wins(rows, "ours", "arap", "m", higher_is_better=False) == {"better": 2, "tie": 1, "worse": 1, "n": 4}
    assert common.wins(rows, "ours", "arap", "m", higher_is_better=True) == {"better": 1, "tie": 1, "worse": 2, "n": 4}
    cols = [common.Column("label", "Method", "{}"), common.Column("m", "metric", "{:.2f}")]
    summary = list(s.values())
    written = common.write_report(tmp_path / "t", "T", [("", common.markdown_table(summary, cols))], {"s": summary},
                                  summary, cols)
    md = (tmp_path / "t.md").read_text()
    assert "| Ours | 2.75 ± 0.85 |" in md and md.startswith("# T")  # a method's name from the registry
    assert json.loads((tmp_path / "t.json").read_text())["s"][1]["m"] == pytest.approx(3.75)
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == "label,m" and len(written) == 3


def test_settings_tag_follows_settings_and_weights(prior_dir, tmp_path):
    import shutil

    a = common.RunSettings(prior="tiny", model=str(prior_dir), iters_first=4)
    assert a.tag() == common.RunSettings(prior="tiny", model=str(prior_dir), iters_first=4).tag()
    assert a.tag() != common.RunSettings(prior="tiny", model=str(prior_dir), iters_first=5).tag()
    other = tmp_path / "other"
    shutil.copytree(prior_dir, other)
    assert common.RunSettings(prior="tiny", model=str(other), iters_first=4).tag() == a.tag()  # same weights
    weights = other / "unet.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\x00")
    assert common.RunSettings(prior="tiny", model=str(other), iters_first=4).tag() != a.tag()  # retrained prior
    with pytest.raises(SystemExit, match="no embedded prior weights"):
        common.RunSettings(prior="tiny", model=str(tmp_path)).tag()


def test_batch_resumes_keeps_finished_runs_and_records_failures(tmp_path):
    task = common.synth_tasks("2d", 1, ["stool"], planar_vertices=400)[0]
    settings = common.RunSettings(prior="none", iters_first=30, family_candidates=3, family_evals=5)
    root = tmp_path / settings.tag()
    bad_mesh = tmp_path / "bad.obj"
    from conftest import grid_mesh
    from apap_mi.geometry import save_obj

    save_obj(grid_mesh(3), bad_mesh)
    bad_edit = tmp_path / "bad.json"
    bad_edit.write_text(json.dumps({"handles": [{"position": [0, 0, 0], "target": [0, 1, 0]}], "anchors": []}))
    bad = common.FileTask(str(bad_mesh), str(bad_edit))
    keys = ["arap", "lh_only"]
    common.run_batch([task, bad], keys, settings, root, log=lambda s: None)
    m = {k: json.loads((root / task.id / k / "metrics.json").read_text()) for k in keys}
    inst = common.load_instance(root / task.id)
    for k in keys:  # the stored metric is that of the stored result
        V = common.load_result(root, task.id, k)
        from apap_mi.metrics import handle_error

        assert m[k]["handle_error"] == pytest.approx(handle_error(V, inst.edit.handle_ids, inst.edit.handle_targets))
        assert not (root / task.id / k / "state.pt").exists()
    assert m["arap"]["handle_error"] < 1e-6  # hard constraints
    assert m["lh_only"]["handle_error"] < json.loads((root / task.id / "source" / "metrics.json").read_text())["handle_error"]
    rows = common.load_rows(root, [task, bad], keys)
    assert [r["status"] for r in rows] == ["ok", "ok", "failed", "failed"]
    assert "anchor" in rows[2]["error"].lower()

    before = (root / task.id / "arap" / "metrics.json").stat().st_mtime_ns
    (root / task.id / "lh_only" / "metrics.json").unlink()  # as if interrupted during lh_only
    statuses = common.run_batch([task], keys, settings, root, log=lambda s: None)
    assert statuses[0]["ran"] == ["lh_only"]
    assert (root / task.id / "arap" / "metrics.json").stat().st_mtime_ns == before
    again = json.loads((root / task.id / "lh_only" / "metrics.json").read_text())
    assert again["handle_error"] == pytest.approx(m["lh_only"]["handle_error"], rel=1e-9)  # seeded: same result
    assert common.run_batch([task], keys, settings, root, log=lambda s: None) == []  # nothing left to do


def test_a_run_made_under_other_preset_values_is_set_aside_and_run_again(tmp_path):
    import dataclasses

    from apap_mi.presets import preset

    task = common.synth_tasks("2d", 1, ["stool"], planar_vertices=400)[0]
    settings = common.RunSettings(prior="none", iters_first=30, family_candidates=3, family_evals=5)
    root = tmp_path / settings.tag()
    common.run_batch([task], ["lh_only"], settings, root, log=lambda s: None)
    out = root / task.id / "lh_only"
    assert common.stale_fields(root, task.id, "lh_only", settings) == {}

    def ran_with(folder, **changes):
        report = json.loads((folder / "report.json").read_text())
        report["config"].update(changes)
        (folder / "report.json").write_text(json.dumps(report))
        return report["config"]

    ran_with(out, lr_second=0.5)  # a SecondStage value: L_h only does not depend on it
    assert common.stale_fields(root, task.id, "lh_only", settings) == {}
    planar = ran_with(out, keep_planar=False)["keep_planar"]
    assert common.stale_fields(root, task.id, "lh_only", settings) == {"keep_planar": (planar, True)}

    # an SDS method: the embedded 2D row's SecondStage values count
    inst = common.load_instance(root / task.id)
    tiny = common.RunSettings(prior="tiny", family_candidates=3, family_evals=5)
    ours = root / task.id / "ours"
    ours.mkdir()
    resolved = tiny.deform_config(common.METHODS["ours"]).resolved(inst.source, inst.edit)
    (ours / "report.json").write_text(json.dumps({"config": dataclasses.asdict(resolved)}))
    assert common.stale_fields(root, task.id, "ours", tiny) == {}
    ran_with(ours, lr_second=3e-4, optimizer_second="adam")
    now = preset("tiny", "2d")
    assert common.stale_fields(root, task.id, "ours", tiny) == {"lr_second": (3e-4, now.lr_second),
                                                                "optimizer_second": ("adam", now.optimizer_second)}
    # a report made before a field existed ran with that field's default: stale only where the row now differs
    report = json.loads((ours / "report.json").read_text())
    report["config"] = {k: v for k, v in report["config"].items() if k not in ("lr_second", "optimizer_second",
                                                                              "lora_scope")}
    (ours / "report.json").write_text(json.dumps(report))
    assert common.stale_fields(root, task.id, "ours", tiny) == {"optimizer_second": ("adam", now.optimizer_second)}
    assert common.stale_fields(root, task.id, "ours_dds_1draw_nogate_res", tiny) == {}  # no such run
    res = root / task.id / "ours_dds_1draw_nogate_res"
    shutil.copytree(ours, res)
    assert common.stale_fields(root, task.id, "ours_dds_1draw_nogate_res", tiny)["lora_scope"] == (
        "attention", "attention+resnets")
    assert common.stale_fields(root, task.id, "ours_embedded_v1", tiny) == {}  # no such run: nothing to say
    assert common.stale_fields(root, task.id, "arap", tiny) == {}

    # the batch keeps the old run beside the new one and runs the method again
    lines = []
    statuses = common.run_batch([task], ["lh_only"], settings, root, log=lines.append)
    assert statuses[0]["ran"] == ["lh_only"]
    assert json.loads((root / task.id / "lh_only.stale" / "report.json").read_text())["config"]["keep_planar"] is False
    assert json.loads((out / "report.json").read_text())["config"]["keep_planar"] is True
    assert common.stale_fields(root, task.id, "lh_only", settings) == {}
    assert common.run_batch([task], ["lh_only"], settings, root, log=lambda s: None) == []


def test_batch_flags_pick_where_tasks_run():
    import argparse

    from apap_mi.batch import Local, RayCluster

    p = argparse.ArgumentParser()
    common.add_settings_arguments(p, {"iters_first": 4, "iters_second": 2, "lora_steps": 1})
    assert common.batch_backend(p.parse_args([])) == Local(jobs=1)
    assert common.batch_backend(p.parse_args(["--jobs", "3", "--retries", "0"])) == Local(jobs=3, retries=0)
    ray = common.batch_backend(p.parse_args(["--ray", "auto", "--gpus", "0.5", "--memory", "8"]))
    assert isinstance(ray, RayCluster) and ray.address == "auto"
    assert (ray.resources.cpus, ray.resources.gpus, ray.resources.memory_gb) == (1.0, 0.5, 8.0)
    assert common.batch_backend(p.parse_args(["--ray"])).address is None  # a local Ray
    with pytest.raises(SystemExit, match="--gpus is a request to Ray's scheduler; add --ray"):
        common.batch_backend(p.parse_args(["--gpus", "1"]))


# ----------------------------------------------------------------------------------------------
# The scripts


def _summary(path: Path) -> dict:
    return {s["key"]: s for s in json.loads(path.read_text())["summary"]}


def _regenerates(name: str, out: Path, stem: str, extra=(), suffixes=(".md", ".csv", ".json")) -> None:
    """``--from-json`` of a table the script wrote rewrites the same files, byte for byte."""
    again = out / "again"
    assert script(name).main(["--from-json", str(out / f"{stem}.json"), "--out", str(again), *extra]) == 0
    for suffix in suffixes:
        assert (again / f"{stem}{suffix}").read_bytes() == (out / f"{stem}{suffix}").read_bytes(), suffix


def test_table1_quick_and_user_study_folders(shared):
    runs, out, flags = shared
    assert script("table1_giqa").main([*flags, "--edits", "1", "--planar-vertices", "400", "--figure-edits", "1"]) == 0
    s = _summary(out / "table1_giqa_quick.json")
    for k in ("arap", "lh_only", "arap_init", "poisson_init", "ours", "source", "intended"):
        assert s[k]["n"] == 1 and s[k]["giqa"] > 0, k
    assert s["dragdiffusion"]["n"] == 0 and s["ours"]["paper_giqa"] == 4.887
    assert s["arap"]["handle_error"] < 1e-6 < s["source"]["handle_error"]
    md = (out / "table1_giqa_quick.md").read_text()
    assert "DragDiffusion" in md and "not run" in md and "Ours (Poisson init.)" in md
    from PIL import Image

    assert Image.open(out / "table1_giqa_quick.png").size[0] > 7 * 160  # 7 columns of 160 px
    _regenerates("table1_giqa", out, "table1_giqa_quick")
    # the ARAP vs Ours folders build a questionnaire with experiments/user_study.py
    study = next(runs.glob("*/study_2d"))
    assert sorted(p.name for p in next(study.iterdir()).iterdir()) == ["apap.png", "arap.png", "markers.json", "source.png"]
    assert script("user_study").main([str(study), "--out", str(out / "study"), "--per-form", "1", "--vigilance", "0"]) == 0
    assert (out / "study" / "form_00.html").is_file()


def test_bench_tasks_give_their_lora_folder_to_the_methods_that_adapt(tmp_path):
    """apap_mi.bench finds each object's released LoRA; the Alg. 1 rows that adapt the prior load it (and
    name the object from its metadata.json, as the official runs), the others run without it."""
    from test_bench import write_object

    write_object(tmp_path / "apap_2d" / "processed" / "a_cup_0000", "cup", {"0000": (0, 5)})
    lora = tmp_path / "lora_ckpts" / "a_cup_0000"
    lora.mkdir(parents=True)
    (lora / "metadata.json").write_text(json.dumps({"object_name": "cup", "special_token": "sks"}))
    (task,) = common.bench_tasks(tmp_path / "apap_2d", tmp_path / "lora_ckpts")
    assert task.lora_dir == str(lora)
    inst = task.load()
    (tmp_path / "case").mkdir()
    common.save_instance(tmp_path / "case", inst)
    assert inst.lora_dir == common.load_instance(tmp_path / "case").lora_dir == str(lora)
    settings = common.RunSettings(prior="tiny")
    ours = settings.deform_config(common.METHODS["ours"], inst.object_name, inst.lora_dir)
    assert ours.lora_dir == str(lora) and ours.object_name is None
    for key in ("no_lora", "lh_only"):
        other = settings.deform_config(common.METHODS[key], inst.object_name, inst.lora_dir)
        assert other.lora_dir is None and other.object_name == "cup", key


def test_table1_on_an_apap_bench_tree(shared, tmp_path):
    """--bench reads the official layout (mesh, metadata, keypoints) and scores GIQA against --reference images."""
    from apap_mi.edit import write_keypoints
    from apap_mi.geometry import save_obj
    from PIL import Image

    runs, out, flags = shared
    built = sorted(runs.glob("*/2d_*/case.npz"))  # an edit the table test built, else a new one
    inst = common.load_instance(built[0].parent) if built else \
        common.synth_tasks("2d", 1, ["bottle"], planar_vertices=400)[0].load()
    obj = tmp_path / "apap_2d" / "processed" / "a_object_0000"
    obj.mkdir(parents=True)
    plain = inst.source.with_vertices(inst.source.V)
    plain.colors = None  # as official APAP-Bench 2D meshes: texture only
    save_obj(plain, obj / "mesh.obj")
    (obj / "metadata.json").write_text(json.dumps({"object_name": inst.object_name}))
    write_keypoints(inst.edit, inst.source, obj / "keypoints" / "0000")
    ref = tmp_path / "reference" / inst.object_name
    ref.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(13):
        Image.fromarray(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)).save(ref / f"{i}.png")
    bench_out = tmp_path / "out"
    argv = [*flags, "--bench", str(tmp_path / "apap_2d"), "--reference", str(tmp_path / "reference"),
            "--out", str(bench_out), "--figure-edits", "1"]
    assert script("table1_giqa").main(argv) == 0
    data = json.loads((bench_out / "table1_giqa_quick.json").read_text())
    s = {r["key"]: r for r in data["summary"]}
    assert s["ours"]["n"] == 1 and s["ours"]["giqa"] > 0 and s["ours"]["family_distance"] is None
    assert list(data["references"].values()) == [13]
    assert s["arap"]["handle_error"] < 1e-6


@pytest.mark.slow
def test_ablation_quick_reuses_table1_runs(shared):
    runs, out, flags = shared
    table1_runs = sorted(p for p in runs.glob("*/2d_*/ours/metrics.json"))
    stamp = [p.stat().st_mtime_ns for p in table1_runs]
    assert script("ablation_2d").main([*flags, "--edits", "1", "--planar-vertices", "400"]) == 0
    s = _summary(out / "ablation_2d_quick.json")
    for k in ("lh_only", "no_lora", "second_only", "arap_init", "poisson_init", "ours"):
        assert s[k]["n"] == 1, k
    assert [p.stat().st_mtime_ns for p in table1_runs] == stamp  # shared, not rerun
    assert (out / "ablation_2d_quick.png").is_file()
    _regenerates("ablation_2d", out, "ablation_2d_quick")


@pytest.mark.slow
def test_synth_plausibility_and_fig3d_quick(shared):
    runs, out, flags = shared
    argv = [*flags, "--edits-2d", "1", "--edits-3d", "1", "--planar-vertices", "400", "--categories", "stool"]
    assert script("synth_plausibility").main(argv) == 0
    data = json.loads((out / "synth_plausibility_quick.json").read_text())
    for dim in ("2d", "3d"):
        s = {r["key"]: r for r in data["dims"][dim]["summary"]}
        assert all(s[k]["n"] == 1 for k in ("ours", "lh_only", "arap")), dim
        # build(θ') is in the family: the search starts at θ', what is left is meshing vs the exact outline
        assert s["intended"]["chamfer_to_intended"] == 0.0 and s["intended"]["family_distance"] < 0.05
        assert {w["n"] for w in data["dims"][dim]["wins"]} == {1}
    assert (out / "synth_plausibility_quick_2d.png").is_file() and (out / "synth_plausibility_quick_3d.png").is_file()
    _regenerates("synth_plausibility", out, "synth_plausibility_quick", ["--n-reference", "12"])
    # other methods on validation seeds: every method with SDS is compared with each baseline present
    argv_v = [*flags, "--edits-2d", "1", "--edits-3d", "0", "--planar-vertices", "400", "--categories", "stool",
              "--split", "validation", "--methods", "ours_wsds_0.3", "lh_only", "--name", "validation"]
    assert script("synth_plausibility").main(argv_v) == 0
    v = json.loads((out / "validation_quick.json").read_text())
    assert [t.split("_")[2] for t in v["dims"]["2d"]["tasks"]] == ["30000"] and "3d" not in v["dims"]
    assert {(w["method"], w["vs"]) for w in v["dims"]["2d"]["wins"]} == {("Ours (w_sds 0.3)", "Ours (L_h only)")}
    with pytest.raises(SystemExit, match="--methods ours_wsds_0.3 lh_only"):  # the flags of the command that wrote it
        script("synth_plausibility").main(["--from-json", str(out / "validation_quick.json"), "--out", str(out / "x")])
    fig_flags = without(flags, "--n-reference", "--features")  # fig3d_compare scores no GIQA
    assert script("fig3d_compare").main([*fig_flags, "--categories", "stool", "--size", "48", "--render-spp", "2"]) == 0
    from PIL import Image

    w, h = Image.open(out / "fig3d_compare_quick.png").size
    assert w > 9 * 48 and h > 48
    _regenerates("fig3d_compare", out, "fig3d_compare_quick", suffixes=(".md", ".json"))


def test_outside_family_quick(shared):
    """Cases outside the families: every method is scored against the L_h-only result, which scores as
    itself (IoU 1, no move). The default skips the SecondStage there, so it is the L_h result too;
    --no-skip-unknown runs it inside the trust region, whose alpha is read from report.json."""
    runs, out, flags = shared
    argv = [*without(flags, "--n-reference", "--features"), "--dims", "2d", "--cases", "1",
            "--methods", "ours", "ours_no_skip", "lh_only", "arap"]
    assert script("outside_family").main(argv) == 0
    data = json.loads((out / "outside_family_quick.json").read_text())
    rows = {r["key"]: r for r in data["dims"]["2d"]["rows"]}
    assert set(rows) == {"ours", "ours_no_skip", "lh_only", "arap"} and all(r["status"] == "ok" for r in rows.values())
    for key in ("lh_only", "ours"):
        assert rows[key]["iou_vs_lh"] == 1.0 and rows[key]["max_move"] == 0.0, key
    assert rows["arap"]["max_move"] > 0.0 and rows["arap"]["alpha"] is None
    assert 0.0 <= rows["ours_no_skip"]["alpha"] <= 1.0
    assert all(-1.0 <= r["similarity"] <= 1.0 + 1e-6 for r in rows.values())
    assert (out / "outside_family_quick_2d.png").is_file()


def test_outside_cases_on_disk_are_rebuilt_when_their_code_changes(tmp_path, monkeypatch):
    """outside_family.tasks_for writes the cases once and reuses them, until the hash of the code that
    builds them (apap_mi.synth.outside) differs from the one the files were built by."""
    from apap_mi.synth import outside

    mod = script("outside_family")
    built = []

    def fake_write_cases(folder, dim):
        built.append(dim)
        (folder / "cases.json").parent.mkdir(parents=True, exist_ok=True)
        entry = {"name": f"case{len(built)}", "mesh": "m.obj", "edit": "e.json", "object_name": "thing"}
        (folder / "cases.json").write_text(json.dumps({"cases": [entry]}))

    monkeypatch.setattr(outside, "write_cases", fake_write_cases)
    first = mod.tasks_for("2d", tmp_path, None)
    again = mod.tasks_for("2d", tmp_path, None)
    assert built == ["2d"] and [t.id for t in first] == [t.id for t in again] == ["2d_case1"]
    index = json.loads((tmp_path / "cases.json").read_text())
    index["built_by"] = "older code"
    (tmp_path / "cases.json").write_text(json.dumps(index))
    assert [t.id for t in mod.tasks_for("2d", tmp_path, None)] == ["2d_case2"] and built == ["2d", "2d"]


@pytest.mark.slow
def test_jobs_use_a_process_pool(tmp_path):
    tasks = common.synth_tasks("2d", 2, ["stool", "vase"], planar_vertices=400)
    settings = common.RunSettings(prior="none", iters_first=5, family_candidates=3, family_evals=5)
    statuses = common.run_batch(tasks, ["arap", "lh_only"], settings, tmp_path, jobs=2, log=lambda s: None)
    assert sorted(s["task"] for s in statuses) == sorted(t.id for t in tasks)
    assert all(s["ran"] == ["arap", "lh_only"] and not s["failed"] for s in statuses)


def test_bench_deform_variants_parse_and_their_ratios_are_of_the_medians():
    """--compare LABEL:FIELD=VALUE,...: JSON values, DeformConfig fields only; each variant's median wall
    time over the first variant's, per case."""
    import argparse

    bench = script("bench_deform")
    assert bench.parse_variant("t2:torch_threads=2,sds_variant=dds") == ("t2", {"torch_threads": 2, "sds_variant": "dds"})
    assert bench.parse_variant("defaults:") == ("defaults", {})
    for bad in ("no_label_or_colon", ":torch_threads=2", "x:threads=2", "x:torch_threads"):
        with pytest.raises(argparse.ArgumentTypeError, match="FIELD=VALUE"):
            bench.parse_variant(bad)
    rows = [{"case": "2d", "variant": v, "total_s": s, "s2_per_iter": s / 100}
            for v, s in (("a", 10.0), ("b", 6.0), ("a", 14.0), ("b", 8.0), ("a", 12.0), ("b", 100.0))]
    ratios = {r["variant"]: r for r in bench.ratio_rows(rows, [("a", {}), ("b", {"torch_threads": 2})])}
    assert ratios["a"]["median_s"] == 12.0 and ratios["a"]["ratio"] == 1.0 and ratios["a"]["runs"] == 3
    assert ratios["b"]["median_s"] == 8.0 and ratios["b"]["ratio"] == pytest.approx(8 / 12)  # the outlier is ignored
    assert ratios["b"]["median_s2_per_iter"] == pytest.approx(0.08)


def test_bench_embedded_unet_times_every_variant_against_the_contiguous_one_thread_call(tmp_path):
    assert script("bench_embedded_unet").main(["--batches", "2", "--repeats", "2", "--calls", "1",
                                               "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "bench_embedded_unet.json").read_text())
    assert {(r["layout"], r["threads"]) for r in data["rows"]} == {(a, b) for a in ("contiguous", "channels_last")
                                                                    for b in (1, 2)}
    assert all(len(r["seconds"]) == 2 and min(r["seconds"]) > 0 for r in data["runs"])
    ref = next(r for r in data["rows"] if r["layout"] == "contiguous" and r["threads"] == 1)
    assert ref["ratio"] == 1.0 and all(r["ratio"] > 0 for r in data["rows"])
    _regenerates("bench_embedded_unet", tmp_path, "bench_embedded_unet", [], suffixes=(".md", ".json"))


@pytest.mark.slow
def test_bench_deform_quick(tmp_path):
    assert script("bench_deform").main(["--quick", "--prior", "none", "--cases", "2d", "--iters-first", "3",
                                        "--frame-every", "0", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "bench_deform_quick.json").read_text())
    (row,) = data["rows"]
    assert row["case"] == "2d" and row["M"] == 3 and 3000 < row["faces"] < 7000
    assert 0 < row["stage1_s"] <= row["total_s"] and 0.1 < row["peak_gb"] < 8
    _regenerates("bench_deform", tmp_path, "bench_deform_quick", ["--frame-every", "0"], suffixes=(".md", ".json"))


@pytest.mark.slow
def test_bench_scale_runs_two_revisions_side_by_side(tmp_path):
    """A 162-vertex case of bench_scale.py against the committed HEAD: one row per code, a ratio row."""
    assert script("bench_scale").main(["--sizes", "2", "--iters-first", "3", "--iters-second", "2", "--baseline", "HEAD",
                                       "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "bench_scale.json").read_text())
    assert [(r["code"], r["vertices"]) for r in data["rows"]] == [("baseline", 162), ("this", 162)]
    assert all(r["measured_its"] == "3+2" and r["stage2_it_s"] > 0 and 0.1 < r["peak_gb"] < 8 for r in data["rows"])
    (ratio,) = data["ratios"]
    assert ratio["stage1_it"] > 0 and np.isfinite(ratio["max_dV"])
    assert "apap_baseline_" in data["runs"][0]["code"]  # the exported revision's apap_mi ran, not this tree's
    assert Path(data["runs"][1]["code"]) == Path(__file__).resolve().parents[1]
    with pytest.raises(SystemExit, match="--baseline nosuchrev"):
        script("bench_scale").main(["--sizes", "2", "--baseline", "nosuchrev", "--out", str(tmp_path)])


@pytest.mark.slow
def test_complex_deform_plumbing(tmp_path):
    """One case of the complex-deformation script with prior 'none' (every Alg. 1 row is L_h only), tiny pictures."""
    assert script("complex_deform").main(["--prior", "none", "--cases", "neck", "--iters-first", "3", "--size", "32",
                                          "--render-spp", "1", "--out", str(tmp_path), "--runs", str(tmp_path / "runs")]) == 0
    data = json.loads((tmp_path / "complex_deform.json").read_text())
    rows = {r["key"]: r for r in data["rows"]}
    assert set(rows) >= {"source", "arap", "lh", "lh_transforms", "transforms_poisson_only", "apap_transforms_poisson"}
    assert rows["transforms_poisson_only"]["handle_error"] < 1e-6  # the handles met by the hard-constraint solve
    assert rows["transforms_poisson_only"]["chamfer_to_intended"] < rows["arap"]["chamfer_to_intended"]
    assert (tmp_path / "complex_deform.png").is_file()
    _regenerates("complex_deform", tmp_path, "complex_deform", suffixes=(".md", ".json"))


def _validation_2d(stem: str, *methods: str, edits: int = 8, seed: int | None = None) -> tuple:
    """A STORED_TABLES entry of a synth_plausibility batch on 2D validation edits (60 GIQA references)."""
    flags = ["--split", "validation", "--edits-2d", str(edits), "--edits-3d", "0", "--name", stem, "--n-reference", "60",
             *(["--seed", str(seed)] if seed is not None else []), "--methods", *methods]
    return ("synth_plausibility", stem, flags, (".md", ".csv", ".json"))


STORED_TABLES = [  # (script, results stem, the flags of the command that wrote it, files written)
    ("table1_giqa", "table1_giqa", [], (".md", ".csv", ".json")),
    ("gate_signals", "gate_signals", [], (".md", ".json")),
    ("gate_signals", "gate_signals_3d", ["--name", "gate_signals_3d"], (".md", ".json")),
    ("synth_plausibility", "validation_3d", ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name",
                                              "validation_3d", "--n-reference", "60", "--methods", "ours",
                                              "ours_embedded_v1", "ours_uadam_1e-3", "lh_only", "arap"],
     (".md", ".csv", ".json")),
    ("ablation_2d", "ablation_2d", [], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility",
     ["--methods", "ours", "ours_tmax_0.5", "ours_tmax_0.5_lr2_3e-4", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "sds_strength", ["--split", "validation", "--name", "sds_strength", "--methods", "ours",
                                             "ours_lr2_3e-4", "ours_wsds_0.3", "ours_tmax_0.5", "ours_tmax_0.3",
                                             "ours_tmax_0.5_lr2_3e-4", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_embedded", ["--name", "synth_plausibility_embedded", "--n-reference", "60",
                                                            "--edits-2d", "12", "--edits-3d", "0", "--methods", "ours",
                                                            "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_embedded_3d", ["--name", "synth_plausibility_embedded_3d", "--n-reference",
                                                               "60", "--edits-2d", "0", "--edits-3d", "12", "--methods",
                                                               "ours", "ours_embedded_v1", "ours_uadam_1e-3", "lh_only",
                                                               "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "anneal_validation", ["--split", "validation", "--name", "anneal_validation", "--methods",
                                                  "ours", "ours_anneal_0.25", "lh_only"], (".md", ".csv", ".json")),
    _validation_2d("validation_dds", "ours_uadam_gate", "ours_dds", "ours_dds_nogate", "lh_only", "arap"),
    _validation_2d("validation_dds_draws", "ours_dds_1draw", "ours_dds", "lh_only", "arap"),
    ("synth_plausibility", "validation_dds_3d", ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name",
                                                  "validation_dds_3d", "--n-reference", "60", "--methods", "ours_dds",
                                                  "lh_only"], (".md", ".csv", ".json")),
    ("synth_plausibility", "gate_validation", ["--split", "validation", "--edits-2d", "8", "--edits-3d", "0", "--name",
                                                "gate_validation", "--methods", "ours_embedded_v1", "ours_uadam_1e-3",
                                                "ours_uadam_gate", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "region_validation_3d", ["--split", "validation", "--edits-2d", "0", "--edits-3d", "3",
                                                     "--name", "region_validation_3d", "--methods", "ours_region_0.04",
                                                     "lh_only_region_0.04"], (".md", ".csv", ".json")),
    ("synth_plausibility", "draws4_validation", ["--split", "validation", "--edits-2d", "8", "--edits-3d", "0",
                                                  "--name", "draws4_validation", "--methods", "ours_draws_4",
                                                  "ours_uadam_gate", "lh_only"], (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_step7000", ["--split", "validation", "--edits-2d", "8", "--edits-3d", "0",
                                                    "--name", "validation_step7000", "--methods", "ours", "lh_only",
                                                    "arap"], (".md", ".csv", ".json")),
    _validation_2d("validation_nogate_shipped", "ours_dds_1draw_nogate", "ours_dds_1draw", "lh_only"),
    ("gate_signals", "gate_signals_nogate_shipped", ["--name", "gate_signals_nogate_shipped"], (".md", ".json")),
    _validation_2d("validation_data240", "ours_dds_1draw_nogate", "lh_only"),
    ("gate_signals", "gate_signals_data240", ["--name", "gate_signals_data240"], (".md", ".json")),
    _validation_2d("validation_nogate_shipped_seed1", "ours_dds_1draw_nogate", "lh_only", seed=1),
    _validation_2d("validation_data240_seed1", "ours_dds_1draw_nogate", "lh_only", seed=1),
    _validation_2d("validation_lora_res", "ours_dds_1draw_nogate_res", "ours_dds_1draw_nogate", "lh_only"),
    _validation_2d("validation_lora_res_seed1", "ours_dds_1draw_nogate_res", "ours_dds_1draw_nogate", "lh_only", seed=1),
    ("synth_plausibility", "synth_plausibility_embedded_lora_res",
     ["--name", "synth_plausibility_embedded_lora_res", "--n-reference", "60", "--edits-2d", "12", "--edits-3d", "0",
      "--methods", "ours_res", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("lora_fit", "lora_fit", ["--variants", "none:0", "attention:60", "attention+resnets:60", "attention:300"],
     (".md", ".json")),
    ("synth_plausibility", "synth_plausibility_embedded_data240",
     ["--name", "synth_plausibility_embedded_data240", "--n-reference", "60", "--edits-2d", "12", "--edits-3d", "0",
      "--methods", "ours", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("fig3d_compare", "fig3d_compare", [], (".md", ".json")),
    ("bench_deform", "bench_deform", [], (".md", ".json")),
    ("bench_deform", "bench_deform_trace", ["--name", "bench_deform_trace"], (".md", ".json")),
    _validation_2d("validation_dds_lr", "ours_dds_lr2_2e-3", "ours_dds_1draw", "lh_only"),
    _validation_2d("validation_dds_cfg", "ours_dds_cfg_10", "ours_dds_cfg_1", "ours_dds_1draw", "lh_only"),
    ("bench_embedded_unet", "bench_embedded_unet", [], (".md", ".json")),
    _validation_2d("validation_gate24", "ours_dds_1draw", "ours_dds_1draw_nogate", "lh_only", edits=24),
    _validation_2d("validation_gate24_seed1", "ours_dds_1draw_nogate", "lh_only", edits=24, seed=1),
    ("gate_threshold", "gate_threshold", [], (".md", ".json")),
    _validation_2d("validation_smooth015", "ours_smooth_0.15", "ours_dds_1draw", "lh_only", edits=24),
    ("complex_deform", "complex_deform", [], (".md", ".json")),
    _validation_2d("validation_prior64", "ours_dds_1draw_nogate", "lh_only", edits=24),
    ("gate_threshold", "gate_threshold_prior64", ["--name", "gate_threshold_prior64"], (".md", ".json")),
    ("bench_deform", "bench_prior64", ["--name", "bench_prior64"], (".md", ".json")),
    ("prior_scaling", "prior64_scaling", [], (".md", ".json")),
    ("prior_scaling", "prior64w_scaling", [], (".md", ".json")),
    _validation_2d("validation_prior64w", "ours_dds_1draw_nogate", "lh_only", edits=24),
    _validation_2d("validation_dds_k3", "ours_dds_k3_nogate", "lh_only", edits=12),
    _validation_2d("validation_ceiling", "oracle_intended", "lh_only", edits=12),
    _validation_2d("validation_ceiling16", "oracle_intended_16", "lh_only", edits=12),
    ("prior_images", "prior_images", ["--edits-2d", "24"], (".md", ".json")),
    ("prior_images", "prior_images_lora", ["--edits-2d", "12", "--lora"], (".md", ".json")),
    ("prior_images", "prior_images_far", ["--edits-2d", "24", "--rig", "2d_far"], (".md", ".json")),
    _validation_2d("validation_far", "ours_dds_1draw_nogate_far", "lh_only", edits=12),
    _validation_2d("validation_prior24", "ours_dds_1draw_nogate", "lh_only", edits=12),
    ("prior_scaling", "prior24_scaling", [], (".md", ".json")),
    _validation_2d("validation_exemplar", "exemplar_dds_nogate", "exemplar_sds_nogate", "lh_only", edits=12),
    _validation_2d("validation_exemplar_k16", "exemplar_k16_sds_nogate", "exemplar_k16_sds_framed_nogate", "lh_only",
                   edits=12),
    _validation_2d("validation_exemplar_k16_t025", "exemplar_k16_sds_framed_t025_nogate", "lh_only", edits=12),
    ("synth_plausibility", "validation_exemplar_lr",
     _validation_2d("validation_exemplar_lr", "exemplar_k16_sds_framed_lr2e-3_nogate",
                    "exemplar_k16_sds_framed_lr4e-3_nogate", "lh_only", edits=12)[2] + ["--prior", "exemplar"],
     (".md", ".csv", ".json")),
    ("gate_threshold", "gate_exemplar_sds", ["--name", "gate_exemplar_sds"], (".md", ".json")),
    ("synth_plausibility", "validation_exemplar_3d",
     ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name", "validation_exemplar_3d", "--n-reference",
      "60", "--prior", "exemplar", "--methods", "exemplar3d_k16_sds_framed", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_exemplar_3d_b",
     ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name", "validation_exemplar_3d_b", "--n-reference",
      "60", "--prior", "exemplar", "--methods", "exemplar3d_k16_sds_framed_t025", "exemplar3d_k16_sds", "lh_only"],
     (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_contact_3d",
     ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name", "validation_contact_3d", "--n-reference", "60",
      "--prior", "exemplar", "--methods", "ours_contact", "contact_only", "exemplar3d_k16_sds_framed", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_sym_fast_3d",
     ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name", "validation_sym_fast_3d", "--n-reference", "60",
      "--prior", "exemplar", "--methods", "contact_sym_only", "contact_sym10_only", "contact_sym100_only", "contact_only", "lh_only"], (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_sym_b_3d",
     ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8", "--name", "validation_sym_b_3d", "--n-reference", "60",
      "--prior", "exemplar", "--methods", "ours_contact_sym10", "contact_sym10_only", "lh_only"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_exemplar",
     ["--name", "synth_plausibility_exemplar", "--n-reference", "60", "--edits-2d", "12", "--edits-3d", "0", "--prior",
      "exemplar", "--methods", "ours", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_exemplar_3d",
     ["--name", "synth_plausibility_exemplar_3d", "--n-reference", "60", "--edits-2d", "0", "--edits-3d", "12", "--prior",
      "exemplar", "--methods", "ours", "exemplar3d_k16_sds_framed", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "validation_sym_2d",
     _validation_2d("validation_sym_2d", "ours_contact", "ours_contact_sym10", "ours", "contact_sym10_only", "contact_only",
                    "lh_only", "arap", edits=12)[2] + ["--prior", "exemplar"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_structure",
     ["--name", "synth_plausibility_structure", "--n-reference", "60", "--edits-2d", "12", "--edits-3d", "0", "--prior",
      "exemplar", "--methods", "ours", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_structure_3d",
     ["--name", "synth_plausibility_structure_3d", "--n-reference", "60", "--edits-2d", "0", "--edits-3d", "12", "--prior",
      "exemplar", "--methods", "ours", "lh_only", "arap"], (".md", ".csv", ".json")),
    ("prior_images", "prior_images_exemplar", ["--edits-2d", "12"], (".md", ".json")),
    ("prior_images", "prior_images_exemplar_k16", ["--edits-2d", "12"], (".md", ".json")),
    ("prior_scaling", "prior_scaling", [], (".md", ".json")),
    ("prior_scaling", "prior_scaling_v1", [], (".md", ".json")),
    ("synth_plausibility", "validation_prior64_3d", ["--split", "validation", "--edits-2d", "0", "--edits-3d", "8",
                                                      "--name", "validation_prior64_3d", "--n-reference", "60",
                                                      "--methods", "ours_uadam_1e-3", "lh_only"], (".md", ".csv", ".json")),
    ("synth_plausibility", "synth_plausibility_embedded_prior64",
     ["--name", "synth_plausibility_embedded_prior64", "--n-reference", "60", "--edits-2d", "12", "--edits-3d", "0",
      "--methods", "ours_gate_0.05", "lh_only", "arap"], (".md", ".csv", ".json")),
]


@pytest.mark.parametrize("name, stem, flags, suffixes", STORED_TABLES, ids=[t[1] for t in STORED_TABLES])
def test_stored_tables_regenerate_from_their_json(tmp_path, name, stem, flags, suffixes):
    """Every table in experiments/results/ is what the script writes from the rows stored in its JSON."""
    results = common.RESULTS
    assert script(name).main(["--from-json", str(results / f"{stem}.json"), "--out", str(tmp_path), *flags]) == 0
    for suffix in suffixes:
        assert (tmp_path / f"{stem}{suffix}").read_bytes() == (results / f"{stem}{suffix}").read_bytes(), suffix


def test_gate_threshold_scores_a_gate_exactly_from_ungated_runs():
    """A gate at tau takes the ungated result where gap >= tau and L_h only's elsewhere: no gate gives the
    ungated win counts, a gate above every gap gives only ties, and the rule prefers the current threshold."""
    gt = script("gate_threshold")
    metrics = lambda c, f: {"chamfer_to_intended": c, "family_distance": f, "iou_distance_to_intended": 0.1,  # noqa: E731
                            "giqa": 0.1}
    edits = [  # gap, SecondStage (Chamfer, family), L_h only (Chamfer, family)
        {"task": "a", "gap": 0.30, "ungated": metrics(0.01, 0.10), "baseline": metrics(0.02, 0.20)},  # helped
        {"task": "b", "gap": 0.12, "ungated": metrics(0.03, 0.10), "baseline": metrics(0.02, 0.20)},  # mixed
        {"task": "c", "gap": 0.04, "ungated": metrics(0.01, 0.10), "baseline": metrics(0.02, 0.20)},  # helped
        {"task": "d", "gap": 0.01, "ungated": metrics(0.05, 0.30), "baseline": metrics(0.02, 0.20)},  # harmed
    ]
    none, high = gt.score(edits, -1.0), gt.score(edits, 1.0)
    assert none["runs"] == 4 and none["chamfer_to_intended"] == {"better": 2, "tie": 0, "worse": 2}
    assert none["family_distance"] == {"better": 3, "tie": 0, "worse": 1} and none["net"] == 2
    assert high["runs"] == 0 and high["net"] == 0 and high["chamfer_to_intended"]["tie"] == 4
    assert high["mean_chamfer_to_intended"] == pytest.approx(0.02)
    mid = gt.score(edits, 0.03)  # runs on a, b, c: d (the harmed one) keeps L_h only's result
    assert mid["runs"] == 3 and mid["net"] == 4
    assert mid["mean_chamfer_to_intended"] == pytest.approx((0.01 + 0.03 + 0.01 + 0.02) / 4)
    scores = [gt.score(edits, t) for t in (-1.0, 0.0, 0.03, 0.1, 0.2)]
    assert gt.choose(scores, current=0.1)["tau"] == 0.03  # the most net wins
    tied = [gt.score(edits, t) for t in (0.02, 0.03)]  # the same edits run: equal scores, the highest is taken
    assert gt.choose(tied, current=0.1)["tau"] == 0.03 and gt.choose(tied, current=0.02)["tau"] == 0.02


def test_gate_threshold_reads_gaps_from_gated_runs_or_computes_them(tmp_path):
    """Gaps come from the gated run's report.json; with ``gap_of`` (new weights, no gated runs) they are
    computed per run folder, and the gated-against-ungated check is then not made (None)."""
    gt = script("gate_threshold")
    row = lambda task, key, c: {"task": task, "key": key, "status": "ok", "category": "table",  # noqa: E731
                                "chamfer_to_intended": c, "family_distance": 0.1}
    batch = {"runs": str(tmp_path), "settings": {"seed": 0},
             "dims": {"2d": {"tasks": ["a", "b"], "rows": [row("a", "nogate", 0.01), row("a", "lh", 0.02),
                                                            row("b", "nogate", 0.03), row("b", "lh", 0.02)]}}}
    report = tmp_path / "a" / "gated" / "report.json"
    report.parent.mkdir(parents=True)
    report.write_text(json.dumps({"safeguards": {"gate": {"gap": 0.25, "runs_second_stage": True}}}))
    edits, check = gt.batch_edits(batch, "gated", "nogate", "lh")
    assert [e["task"] for e in edits] == ["a"] and edits[0]["gap"] == 0.25  # b has no gated run: left out
    assert check == 0.0  # a's gated run has no result.npz to compare
    seen = []
    edits, check = gt.batch_edits(batch, "gated", "nogate", "lh",
                                  gap_of=lambda folder: seen.append(folder.name) or {"a": 0.3, "b": -0.1}[folder.name])
    assert seen == ["a", "b"] and [e["gap"] for e in edits] == [0.3, -0.1] and check is None
    assert edits[1]["ungated"]["chamfer_to_intended"] == 0.03 and edits[1]["baseline"]["chamfer_to_intended"] == 0.02


def test_gate_threshold_gaps_from_prior_names_a_missing_run_folder(tmp_path):
    """--gaps-from-prior on a batch whose runs are not on this machine stops with what to run, not a traceback."""
    batch = json.loads((common.RESULTS / "validation_prior64.json").read_text())
    batch["runs"] = str(tmp_path / "runs")
    path = tmp_path / "batch.json"
    path.write_text(json.dumps(batch))
    with pytest.raises(SystemExit, match="no run folder .*synth_plausibility.py"):
        script("gate_threshold").main(["--batch", str(path), "--gaps-from-prior", "--out", str(tmp_path)])


def test_prior_scaling_summary_compares_the_chosen_method_on_the_edits_both_ran():
    """prior_scaling's per-weights row: means and wins of ``--method`` against L_h only, on the edits where both
    ran (an edit missing either is left out of both means), and a method that did not run gives no edits."""
    ps = script("prior_scaling")
    row = lambda task, key, c, f: {"task": task, "key": key, "chamfer_to_intended": c, "family_distance": f}  # noqa: E731
    entry = {"label": "step 1000", "step": 1000, "heldout_eval": 0.02, "rows": [
        row("a", "ours_dds_1draw_nogate", 0.01, 0.30), row("a", "lh_only", 0.02, 0.20),
        row("b", "ours_dds_1draw_nogate", 0.05, 0.10), row("b", "lh_only", 0.02, 0.20),
        row("c", "ours_dds_1draw_nogate", 0.00, 0.00),  # L_h only missing: not counted
        row("d", "lh_only", 0.09, 0.90)]}  # the method missing: not counted
    s = ps.summary(entry, "ours_dds_1draw_nogate")
    assert s["n"] == 2
    assert s["chamfer_to_intended_ours"] == pytest.approx(0.03) and s["chamfer_to_intended_lh"] == pytest.approx(0.02)
    assert s["chamfer_to_intended_wins"] == "1/2" and s["family_distance_wins"] == "1/2"
    assert ps.summary(entry, "ours")["n"] == 0
    with pytest.raises(SystemExit):
        ps.parse(["--train-dir", "x", "--method", "no_such_method"])


def test_the_ceiling_prior_pulls_a_render_towards_the_intended_render_and_holds_it_there():
    """experiments/oracle.py: the gradient w.r.t. the model-space render is x_0 - x_0^intended, the intended
    shape's render composited over the render's own background (read from its corner); zero for a render that
    is the intended one (a fixed point), and pointing from it elsewhere."""
    import torch

    from experiments.oracle import IntendedImagePrior

    g = torch.Generator().manual_seed(0)
    rgb, mask = torch.zeros(8, 8, 3), torch.zeros(8, 8)
    rgb[2:6, 3:5], mask[2:6, 3:5] = torch.rand(4, 2, 3, generator=g), 1.0

    class Renderer:  # the intended shape's renderer: one view, rgb over black and its mask
        mesh = type("Mesh", (), {"V": np.zeros((3, 3))})
        num_views = 1

        def __call__(self, V, view=0, seed=0, background=None, need_mask=True):
            return rgb, mask

    prior = IntendedImagePrior(Renderer(), image_size=8)
    background = torch.tensor([0.2, 0.5, 0.9])
    answer = (rgb + (1 - mask)[..., None] * background).permute(2, 0, 1)[None]

    def grad(x):
        x = x.clone().requires_grad_(True)
        prior.sds_loss(x).backward()
        return x.grad

    assert grad(answer).abs().max() == 0
    other = answer.clone()
    other[..., 2:6, 5] = 0.0  # a column the answer does not have (its corner, the background, kept)
    g_other = grad(other)
    assert g_other[..., 2:6, 5].max() < 0 and g_other[..., :, :2].abs().max() == 0  # darker there: pushed up, only there


def test_prior_images_projection_measures_the_share_of_the_way_to_the_answer():
    """experiments/prior_images.py: along = <m, Δ>/|Δ|² and cos = <m, Δ>/(|m||Δ|): 1 and 1 for the whole way,
    0.5 and 1 for half of it, 0 for a change orthogonal to it, -1 back; NaN where there is no way to go."""
    from experiments.prior_images import projection

    way = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert projection(way, way) == pytest.approx((1.0, 1.0))
    assert projection(0.5 * way, way) == pytest.approx((0.5, 1.0))
    along, cos = projection(np.array([[0.0, 3.0], [0.0, 0.0]]), way)
    assert along == 0.0 and cos == 0.0
    assert projection(-way, way)[0] == -1.0
    assert all(np.isnan(projection(way, np.zeros_like(way))))
