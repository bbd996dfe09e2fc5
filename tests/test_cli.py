"""The command line: every command is registered, and building the parser loads no model library."""

import subprocess
import sys

import pytest

from apap_mi.cli import build_parser

COMMANDS = ["deform", "arap", "render", "synth", "train-prior", "mesh2d", "demo"]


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
