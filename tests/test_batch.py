"""`apap-mi batch`: manifests checked whole, runs here / in worker processes / on Ray, retries, resuming.

The runs are three tiny edits of an 6x6 grid (a few iterations, 32 px renders, ``deterministic``), so
that the results of every backend can be compared with those of ``--jobs 1``. The Ray tests share
one local Ray (2 CPUs, no GPU) started by this module and reached by address, as a cluster would be;
the CLI runs as a user types it, in a subprocess.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from apap_mi.batch import (ClusterError, Local, ManifestError, RayCluster, Resources, Task, check_resources, execute,
                           read_manifest, write_manifest)
from apap_mi.errors import UserError
from conftest import grid_mesh

REPO = Path(__file__).resolve().parents[1]

TINY = {"iters_first": 3, "iters_second": 2, "lora": False, "resolution": 32, "spp": 1, "frame_every": 0,
        "deterministic": True, "object_name": "table"}
"""An Alg. 1 run of a second or two with the embedded prior, bitwise reproducible (on a grid named as a
category the prior knows, so its SecondStage runs)."""
LH = {"prior": "none", "iters_first": 4, "frame_every": 0, "checkpoint_every": 1, "deterministic": True}
"""L_h only with a checkpoint every iteration (a retried attempt continues from it)."""


def write_inputs(folder: Path) -> Path:
    """grid.obj with two edits (top corner up, top corner right) and a 3-run manifest; returns the manifest."""
    from apap_mi.geometry import save_obj

    folder.mkdir(parents=True, exist_ok=True)
    mesh = grid_mesh(6, jitter=0.3)
    save_obj(mesh, folder / "grid.obj")
    V = mesh.normalization.to_input(mesh.V)
    top, bottom = V[np.argmax(V[:, 0] + V[:, 1])], V[np.argmin(V[:, 0] + V[:, 1])]
    for name, move in (("up", [0.0, 0.2, 0.0]), ("right", [0.15, 0.0, 0.0])):
        edit = {"handles": [{"position": top.tolist(), "target": (top + move).tolist()}],
                "anchors": [{"position": bottom.tolist()}]}
        (folder / f"{name}.json").write_text(json.dumps(edit))
    lines = [{"name": "up_apap", "mesh": "grid.obj", "edit": "up.json", "method": "apap", "config": TINY},
             {"name": "right_lh", "mesh": "grid.obj", "edit": "right.json", "method": "lh_only", "config": LH},
             {"name": "up_arap", "mesh": "grid.obj", "edit": "up.json", "method": "arap"}]
    manifest = folder / "runs.jsonl"
    manifest.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return manifest


def batch(*argv, env=None, timeout=600) -> subprocess.CompletedProcess:
    """`apap-mi batch ...` in a subprocess, as typed."""
    return subprocess.run([sys.executable, "-m", "apap_mi.cli", "batch", *map(str, argv)], capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=timeout)


def numbers(folder: Path) -> tuple[dict, np.ndarray]:
    """(report.json's numbers, deformed.obj's vertices) of a run folder."""
    from apap_mi.geometry import load_mesh

    report = json.loads((folder / "report.json").read_text())
    keys = ("status", "method", "handle_error_before", "handle_error_after")
    flat = {k: report.get(k) for k in keys}
    for group in ("final_losses", "iterations"):
        value = report.get(group)
        if isinstance(value, dict):  # deform's per loss / stage (ARAP's iterations: one number)
            flat.update({f"{group}.{k}": v for k, v in value.items()})
        else:
            flat[group] = value
    return flat, load_mesh(folder / "deformed.obj", normalise=False).V


def assert_same_runs(a: Path, b: Path, names) -> None:
    for name in names:
        (ra, Va), (rb, Vb) = numbers(a / name), numbers(b / name)
        exact = {k for k, v in ra.items() if not isinstance(v, (int, float))}  # names, None
        assert ra["status"] == "complete" and {k: ra[k] for k in exact} == {k: rb[k] for k in exact}, name
        numeric = {k: v for k, v in ra.items() if k not in exact}
        assert numeric == pytest.approx({k: rb[k] for k in numeric}, rel=1e-9, abs=1e-12), name
        np.testing.assert_allclose(Va, Vb, atol=1e-6, err_msg=name)  # OBJ's printed precision


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    return write_inputs(tmp_path_factory.mktemp("inputs"))


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory) -> Path:
    """The manifest's runs with `--jobs 1` (one after another in the CLI's own process)."""
    out = tmp_path_factory.mktemp("jobs1")
    run = batch(inputs, "--out", out, "--jobs", "1")
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def cluster():
    """The address of a local Ray with 2 CPUs and no GPU (started here, stopped after the module's tests)."""
    ray = pytest.importorskip("ray")
    import logging

    temp = tempfile.mkdtemp(prefix="rb", dir="/tmp")  # short: Ray's socket paths have a length limit
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)  # this checkout, experiments/
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, _temp_dir=temp, object_store_memory=100 * 2**20,
             logging_level=logging.WARNING, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# Manifests


def test_manifest_paths_start_at_its_folder_and_round_trip(tmp_path):
    manifest = write_inputs(tmp_path / "in")
    runs = read_manifest(manifest)
    assert [(r.name, r.method, r.line) for r in runs] == [("up_apap", "apap", 1), ("right_lh", "lh_only", 2),
                                                         ("up_arap", "arap", 3)]
    assert runs[0].mesh == (tmp_path / "in" / "grid.obj").resolve() and runs[0].edit.name == "up.json"
    assert runs[1].overrides() == {**LH, "stages": "first"} and runs[2].overrides() == {}
    again = write_manifest(tmp_path / "elsewhere" / "copy.jsonl", runs)
    assert json.loads(again.read_text().splitlines()[0])["mesh"] == "../in/grid.obj"
    assert [(r.name, r.mesh, r.edit, r.config) for r in read_manifest(again)] == \
        [(r.name, r.mesh, r.edit, r.config) for r in runs]


BAD_LINES = [  # (line 2 of a manifest, what the error must say)
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "method": "apapp"}', "unknown method 'apapp'"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "config": {"iter_first": 3}}', "did you mean 'iters_first'"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "config": {"iters_first": "3"}}', "must be a whole number"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "config": {"lora": 1}}', "must be true or false"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "config": {"spp": 0}}', "--spp must be at least 1"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "config": {"prior": "big"}}', "prior must be one of"),
    ('{"name": "a", "mesh": "grid.obj", "edit": "up.json"}', "also on line 1"),
    ('{"name": "b", "mesh": "nothere.obj", "edit": "up.json"}', "mesh file not found"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "handles": "h.txt"}', "give \"edit\""),
    ('{"name": "../b", "mesh": "grid.obj", "edit": "up.json"}', "must be a folder name"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "seed": 1}', "unknown key 'seed'"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "method": "lh_only", "config": {"stages": "both"}}',
     "leave 'stages' out"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json", "method": "arap", "config": {"iters_first": 3}}',
     "'iters_first' has no effect on ARAP"),
    ('{"name": "b", "mesh": "grid.obj", "edit": "up.json",}', "not valid JSON"),
]


@pytest.mark.parametrize("line, message", BAD_LINES)
def test_manifest_errors_name_the_line_and_the_fix(tmp_path, line, message):
    manifest = write_inputs(tmp_path)
    first = '{"name": "a", "mesh": "grid.obj", "edit": "up.json"}'
    manifest.write_text(f"{first}\n{line}\n")
    with pytest.raises(ManifestError) as info:
        read_manifest(manifest)
    assert str(info.value).startswith(f"{manifest}:2: ") and message in str(info.value), str(info.value)


def test_every_bad_line_is_counted(tmp_path):
    manifest = write_inputs(tmp_path)
    good = '{"name": "a", "mesh": "grid.obj", "edit": "up.json"}'
    bad = '{"name": "b%d", "mesh": "grid.obj", "edit": "up.json", "method": "x"}'
    manifest.write_text("\n".join([good, bad % 1, "# skipped", "", bad % 2, bad % 3]) + "\n")
    with pytest.raises(ManifestError, match=r"runs.jsonl:2: unknown method 'x'.*\(2 more lines with problems: 5, 6\)"):
        read_manifest(manifest)


def test_cli_checks_the_whole_manifest_before_running_anything(tmp_path):
    manifest = write_inputs(tmp_path)
    with open(manifest, "a") as f:
        f.write('{"name": "late", "mesh": "grid.obj", "edit": "up.json", "config": {"iters_frist": 2}}\n')
    run = batch(manifest, "--out", tmp_path / "out")
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.strip().splitlines() == [
        f"apap-mi: error: {manifest}:4: config: unknown config field 'iters_frist' (did you mean 'iters_first'?)"]
    assert not (tmp_path / "out").exists()
    run = batch(write_inputs(tmp_path / "ok"), "--out", tmp_path / "out", "--gpus", "1")
    assert run.returncode == 2 and "--gpus is a request to Ray's scheduler; add --ray" in run.stderr


def test_an_apap_bench_tree_becomes_a_manifest(tmp_path):
    from apap_mi.bench import load_bench, manifest_runs
    from apap_mi.edit import write_keypoints, read_edit_json
    from apap_mi.geometry import load_mesh

    inputs = write_inputs(tmp_path / "in").parent
    obj = tmp_path / "bench" / "a_grid_0000"
    mesh = load_mesh(inputs / "grid.obj")
    obj.mkdir(parents=True)
    (obj / "mesh.obj").write_bytes((inputs / "grid.obj").read_bytes())
    (obj / "metadata.json").write_text(json.dumps({"object_name": "grid"}))
    for name in ("up", "right"):
        write_keypoints(read_edit_json(inputs / f"{name}.json", mesh), mesh, obj / "keypoints" / name)
    runs = manifest_runs(load_bench(tmp_path / "bench"), ["apap", "arap"], config={"iters_first": 3, "region_radius": 0.02})
    assert [r.name for r in runs] == ["a_grid_0000_right_apap", "a_grid_0000_right_arap", "a_grid_0000_up_apap",
                                      "a_grid_0000_up_arap"]
    assert runs[0].config == {"iters_first": 3, "region_radius": 0.02} and runs[1].config == {"region_radius": 0.02}
    back = read_manifest(write_manifest(tmp_path / "bench" / "manifest.jsonl", runs))
    assert [(r.name, r.handles, r.anchors, r.config) for r in back] == [(r.name, r.handles, r.anchors, r.config) for r in runs]
    assert back[0].edit_args()[0] == "--handles"


# ----------------------------------------------------------------------------------------------
# The pieces of the executor


def test_a_folder_is_complete_only_with_a_complete_report(tmp_path):
    from apap_mi.fileio import is_complete

    assert not is_complete(tmp_path / "missing")
    (tmp_path / "deformed.obj").write_text("v 0 0 0\n")  # what a crash can leave
    assert not is_complete(tmp_path)
    (tmp_path / "report.json").write_text('{"status": "comp')
    assert not is_complete(tmp_path)
    (tmp_path / "report.json").write_text('{"status": "running"}')
    assert not is_complete(tmp_path)
    (tmp_path / "report.json").write_text('{"status": "complete"}')
    assert is_complete(tmp_path)


def fails_first(marker: str, attempt: int) -> int:
    """Raises on its first attempt (a transient failure), returns the attempt afterwards."""
    if attempt == 1:
        raise RuntimeError(f"transient failure of {marker}")
    return attempt


def bad_input(attempt: int) -> None:
    raise UserError(f"the edit is wrong (attempt {attempt})")


def test_failures_are_retried_a_bounded_number_of_times_but_bad_inputs_are_not():
    tasks = [Task("flaky", fails_first, ("a",)), Task("bad", bad_input)]
    seen = []
    outcomes = execute(tasks, Local(jobs=1, retries=2), progress=False, on_retry=lambda t, k, e: seen.append((t.name, k, e)))
    assert [(o.name, o.ok, o.value, o.attempts) for o in outcomes] == [("flaky", True, 2, 2), ("bad", False, None, 1)]
    assert outcomes[1].error == "UserError: the edit is wrong (attempt 1)"
    assert seen == [("flaky", 1, "RuntimeError: transient failure of a")]
    (flaky,) = execute(tasks[:1], Local(jobs=1, retries=0), progress=False)
    assert not flaky.ok and flaky.attempts == 1 and "transient failure" in flaky.error


def test_resource_check_refuses_what_no_live_node_has():
    cpu_node = {"Alive": True, "Resources": {"CPU": 8.0, "memory": 32 * 2**30}}
    gpu_node = {"Alive": False, "Resources": {"CPU": 8.0, "GPU": 4.0, "memory": 64 * 2**30}}  # dead: does not count
    check_resources(Resources(cpus=2), [cpu_node, gpu_node])
    with pytest.raises(ClusterError) as info:
        check_resources(Resources(cpus=1, gpus=1), [cpu_node, gpu_node], "head:6379")
    message = str(info.value)
    assert "each run asks for 1 CPU, 1 GPU, but no live node of the Ray cluster at head:6379 has a GPU" in message
    assert "8 CPUs, 0 GPUs, 32.0 GiB memory" in message and "--num-gpus" in message
    with pytest.raises(ClusterError, match="has 16 CPUs"):
        check_resources(Resources(cpus=16), [cpu_node])
    with pytest.raises(ClusterError, match="has 40 GiB of memory"):
        check_resources(Resources(memory_gb=40), [cpu_node])
    check_resources(Resources(gpus=0.5), [{**gpu_node, "Alive": True}])


# ----------------------------------------------------------------------------------------------
# Whole batches


@pytest.mark.slow  # about a minute each: `make test-all`
def test_ray_gives_the_numbers_of_jobs_1(inputs, reference, cluster, tmp_path):
    run = batch(inputs, "--out", tmp_path, "--ray", cluster)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "3 to run (Ray (" in run.stdout and "all 3 runs complete" in run.stdout
    assert_same_runs(reference, tmp_path, ["up_apap", "right_lh", "up_arap"])
    assert numbers(tmp_path / "up_apap")[0]["method"] == "APAP" and numbers(tmp_path / "right_lh")[0]["method"] == "L_h only"
    for name in ("up_apap", "right_lh", "up_arap"):  # each folder as `apap-mi deform`/`arap` leaves it, plus the log
        assert {"report.json", "deformed.obj", "summary.png", "log.txt"} <= {p.name for p in (tmp_path / name).iterdir()}
    assert "[apap-mi batch] up_apap: attempt 1" in (tmp_path / "up_apap" / "log.txt").read_text()
    assert (tmp_path / "up_apap" / "command.json").is_file()  # `apap-mi deform --resume` works on it too
    summary = json.loads((tmp_path / "_batch.json").read_text())
    assert [(r["name"], r["status"], r["attempts"]) for r in summary["runs"]] == \
        [("up_apap", "complete", 1), ("right_lh", "complete", 1), ("up_arap", "complete", 1)]


@pytest.mark.slow  # about a minute each: `make test-all`
def test_a_lost_worker_is_retried_and_a_second_invocation_skips_what_finished(inputs, reference, cluster, tmp_path):
    runs = read_manifest(inputs)
    manifest = write_manifest(inputs.parent / "lh.jsonl", [runs[1]])
    env = {"APAP_MI_BATCH_TEST_KILL": "right_lh"}  # its first attempt ends its worker after iteration 1's checkpoint
    run = batch(manifest, "--out", tmp_path, "--ray", cluster, "--retries", "1", env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "right_lh: attempt 1 failed (worker lost (WorkerCrashedError" in run.stdout
    log = (tmp_path / "right_lh" / "log.txt").read_text()
    assert "ending this worker process at stage 1, iteration 1" in log
    assert "attempt 1 failed: worker lost" in log and "right_lh: attempt 2" in log
    assert "continuing the previous attempt from its state.pt" in log  # the partial folder was not taken as done
    assert_same_runs(reference, tmp_path, ["right_lh"])  # the resumed run ends where the uninterrupted one did
    assert json.loads((tmp_path / "_batch.json").read_text())["runs"][0]["attempts"] == 2

    stamp = (tmp_path / "right_lh" / "report.json").stat().st_mtime_ns
    t0 = time.perf_counter()
    again = batch(manifest, "--out", tmp_path, "--ray", cluster, env=env)
    assert again.returncode == 0 and "1 already complete" in again.stdout and "nothing to run" in again.stdout
    assert (tmp_path / "right_lh" / "report.json").stat().st_mtime_ns == stamp
    assert time.perf_counter() - t0 < 60  # no Ray job, no run


def test_a_gpu_request_without_gpus_fails_fast(inputs, tmp_path):
    """`--ray` alone starts a local Ray (here without GPUs); asking each run for a GPU stops before submitting."""
    pytest.importorskip("ray")
    env = {"CUDA_VISIBLE_DEVICES": "", "RAY_TMPDIR": tempfile.mkdtemp(prefix="rg", dir="/tmp")}
    t0 = time.perf_counter()
    try:
        run = batch(inputs, "--out", tmp_path / "out", "--ray", "--gpus", "1", env=env, timeout=180)
    finally:
        shutil.rmtree(env["RAY_TMPDIR"], ignore_errors=True)
    assert run.returncode == 2, run.stdout[-2000:] + run.stderr[-3000:]
    (line,) = [s for s in run.stderr.splitlines() if s.startswith("apap-mi: error:")]
    assert "each run asks for 1 CPU, 1 GPU, but no live node of the Ray cluster has a GPU" in line and "--num-gpus" in line
    assert time.perf_counter() - t0 < 120
    assert not any(p.is_dir() for p in (tmp_path / "out").iterdir())  # nothing ran


def test_a_cuda_run_on_ray_needs_a_gpu_request(inputs, tmp_path):
    run0 = read_manifest(inputs)[0]
    manifest = write_manifest(tmp_path / "cuda.jsonl", [dataclasses.replace(run0, config={"device": "cuda"})])
    run = batch(manifest, "--out", tmp_path / "out", "--ray", "auto")
    assert run.returncode == 2 and "uses device 'cuda', but the runs ask Ray for no GPU; add --gpus 1" in run.stderr


def test_an_address_where_no_ray_listens_fails_fast(inputs, tmp_path):
    pytest.importorskip("ray")
    run = batch(inputs, "--out", tmp_path / "out", "--ray", "127.0.0.1:1", timeout=120)
    assert run.returncode == 2 and "apap-mi: error: nothing answers at 127.0.0.1:1" in run.stderr, run.stderr[-2000:]


@pytest.mark.slow  # three spawned processes that each import torch and Dr.Jit (as test_jobs_use_a_process_pool)
def test_worker_processes_retry_a_lost_worker(inputs, reference, tmp_path):
    """Without Ray, `--jobs 2` runs each line in its own process; one that dies is tried again."""
    runs = read_manifest(inputs)
    manifest = write_manifest(inputs.parent / "pool.jsonl", runs[1:])
    run = batch(manifest, "--out", tmp_path, "--jobs", "2", env={"APAP_MI_BATCH_TEST_KILL": "right_lh"})
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "right_lh: attempt 1 failed (worker process lost (exit code 75))" in run.stdout
    assert_same_runs(reference, tmp_path, ["right_lh", "up_arap"])


def test_failed_runs_are_listed_with_their_error_and_the_exit_status_says_so(inputs, tmp_path):
    bad_edit = inputs.parent / "far.json"  # the anchor on the handle: a bad input, found by the run, not retried
    edit = json.loads((inputs.parent / "up.json").read_text())
    bad_edit.write_text(json.dumps({**edit, "anchors": [{"position": edit["handles"][0]["position"]}]}))
    lines = [{"name": "ok", "mesh": "grid.obj", "edit": "up.json", "method": "arap"},
             {"name": "broken", "mesh": "grid.obj", "edit": "far.json", "method": "arap"}]
    manifest = inputs.parent / "mixed.jsonl"
    manifest.write_text("".join(json.dumps(line) + "\n" for line in lines))
    run = batch(manifest, "--out", tmp_path)
    assert run.returncode == 1, run.stdout[-2000:] + run.stderr[-3000:]
    assert "1 of 2 runs failed:" in run.stdout
    (failure,) = [s for s in run.stdout.splitlines() if s.startswith("  broken: ")]
    assert "EditError: vertex" in failure and "both a handle and an anchor" in failure and "after 1 attempt" in failure and str(tmp_path / "broken" / "log.txt") in failure
    assert "Traceback" in (tmp_path / "broken" / "log.txt").read_text()
    statuses = {r["name"]: r["status"] for r in json.loads((tmp_path / "_batch.json").read_text())["runs"]}
    assert statuses == {"ok": "complete", "broken": "failed"}


@pytest.mark.slow
def test_experiment_tasks_run_as_ray_tasks(cluster, tmp_path):
    """The experiment scripts' batch layer on Ray: each (edit, all its methods) one task on the cluster."""
    sys.path.insert(0, str(REPO))
    from experiments import common

    tasks = common.synth_tasks("2d", 2, ["stool", "vase"], planar_vertices=400)
    settings = common.RunSettings(prior="none", iters_first=5, family_candidates=3, family_evals=5)
    statuses = common.run_batch(tasks, ["arap", "lh_only"], settings, tmp_path, backend=RayCluster(address=cluster),
                                log=lambda s: None)
    assert sorted(s["task"] for s in statuses) == sorted(t.id for t in tasks)
    assert all(s["ran"] == ["arap", "lh_only"] and not s["failed"] for s in statuses)
    rows = common.load_rows(tmp_path, tasks, ["arap", "lh_only"])
    assert [r["status"] for r in rows] == ["ok"] * 4
