"""The command line: every command is registered, and building the parser loads no model library."""

import subprocess
import sys

import pytest

from apap_mi.cli import build_parser

COMMANDS = ["deform", "arap", "batch", "render", "synth", "train-prior", "mesh2d", "demo", "edit"]


def test_every_command_is_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_help_loads_no_torch_or_diffusers(command):
    """`apap-mi CMD --help` must answer in well under a second: no torch, diffusers or Dr.Jit behind it."""
    code = (
        "import sys\n"
        "from apap_mi.cli import build_parser\n"
        f"try:\n    build_parser().parse_args([{command!r}, '--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in ('torch', 'diffusers', 'drjit', 'mitsuba') if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "HEAVY []", out[-2000:]


def test_deform_exits_without_leaked_native_objects(tmp_path):
    """A run with a SecondStage frees the Cholesky factor before exit: nanobind reports no leaked instance.

    Writing loss.png parses mathtext tick labels, whose caught pyparsing exceptions form reference
    cycles through deform's frames; without a collection the factor outlives the interpreter's modules."""
    from apap_mi.commands.demo import sample_dir

    sample = sample_dir()
    args = [sys.executable, "-m", "apap_mi.cli", "deform", str(sample / "mesh.obj"), "--edit", str(sample / "edit.json"),
            "--out", str(tmp_path / "run"), "--iters-first", "2", "--iters-second", "2", "--no-lora", "--resolution", "32",
            "--spp", "1", "--frame-every", "1"]
    run = subprocess.run(args, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (tmp_path / "run" / "report.json").is_file()
    assert "leaked" not in run.stderr, run.stderr[-3000:]


def test_deform_piped_to_a_file_writes_a_few_progress_lines(tmp_path):
    """With stderr not a terminal each stage's bar is a few whole lines, not one redraw per iteration."""
    from apap_mi.commands.demo import sample_dir
    from apap_mi.progress import LOG_UPDATES

    sample = sample_dir()
    log = tmp_path / "log.txt"
    args = [sys.executable, "-m", "apap_mi.cli", "deform", str(sample / "mesh.obj"), "--edit", str(sample / "edit.json"),
            "--out", str(tmp_path / "run"), "--stages", "first", "--iters-first", "200", "--frame-every", "0"]
    with open(log, "w") as f:
        run = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, text=True)
    text = log.read_text()
    assert run.returncode == 0, text[-3000:]
    bars = [line for line in text.splitlines() if line.startswith("stage 1:")]
    assert "\r" not in text
    assert 2 <= len(bars) <= LOG_UPDATES + 3, text  # first, LOG_UPDATES updates, the closing line
    assert bars[-1].split("|")[0].strip().endswith("100%")


@pytest.mark.parametrize("iters_first, runs", [(5, False), (300, True)])
def test_demo_says_what_the_gate_decided(tmp_path, iters_first, runs):
    """As a user types it (few SecondStage iterations): the demo with the embedded DDPM (whose preset has the gate)
    writes both results and says whether the prior's gate let the SecondStage run (its gap on stdout) or skipped it
    (a warning), as report.json records. After 5 L_h iterations the table has hardly moved, so the prior sees
    nothing to correct; after the preset's 300 its top is tilted and the SecondStage runs."""
    import json

    out = tmp_path / "demo"
    args = [sys.executable, "-m", "apap_mi.cli", "demo", "--out", str(out), "--iters-first", str(iters_first),
            "--iters-second", "2", "--lora-steps", "0", "--prior", "tiny"]
    run = subprocess.run(args, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (out / "deformed.obj").is_file() and (out / "arap" / "deformed.obj").is_file()
    gate = json.loads((out / "report.json").read_text())["safeguards"]["gate"]
    assert gate is not None and gate["runs_second_stage"] == runs, gate
    ran = [line for line in run.stdout.splitlines() if "the SecondStage ran" in line]
    if runs:
        assert len(ran) == 1 and f"{gate['gap']:+.1%}" in ran[0], run.stdout
    else:
        assert not ran and "SecondStage was skipped" in run.stderr, run.stderr[-3000:]


def test_demo_runs_the_default_prior_s_second_stage(tmp_path):
    """`apap-mi demo` as a user types it, with the default prior (the exemplar prior, no gate): the SecondStage runs
    and report.json names the prior and its framed renders."""
    import json

    out = tmp_path / "demo"
    args = [sys.executable, "-m", "apap_mi.cli", "demo", "--out", str(out), "--iters-first", "50", "--iters-second", "3"]
    run = subprocess.run(args, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert "prior 'exemplar'" in run.stdout
    assert report["prior"] == "exemplar" and report["config"]["sds_frame"] == "shape"
    assert report["iterations"] == {"first": 50, "second": 3} and report["safeguards"]["gate"] is None
    assert report["final_losses"]["L_sds"] is not None
    assert (out / "arap" / "deformed.obj").is_file()
