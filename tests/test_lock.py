"""requirements.lock is the set the suite runs with, and it satisfies pyproject.toml's ranges."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[_norm(name)] = version
    return pins


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _direct_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = project["dependencies"] + project["optional-dependencies"]["dev"]
    return [Requirement(r) for r in reqs]


def test_every_direct_dependency_is_locked_within_its_range():
    pins = _lock()
    for req in _direct_requirements():
        if req.name == "torch":  # installed first by `make setup` (TORCH_SPEC), not from the lock
            assert "torch" not in pins
            continue
        assert _norm(req.name) in pins, f"{req.name} is not in requirements.lock: run `make lock`"
        assert req.specifier.contains(pins[_norm(req.name)], prereleases=True), (
            f"requirements.lock pins {req.name}=={pins[_norm(req.name)]}, outside pyproject's {req.specifier}")


def test_manifold3d_is_bounded_below_4():
    (req,) = [r for r in _direct_requirements() if r.name == "manifold3d"]
    assert not req.specifier.contains("4.0.0") and req.specifier.contains("3.5.5")


@pytest.mark.skipif(not (ROOT / ".venv" / ".apap_mi-installed").exists() or
                    not Path(__import__("sys").prefix).samefile(ROOT / ".venv"),
                    reason="runs in the venv that `make setup` built from the lock")
def test_the_running_venv_is_the_lock():
    """`make setup` installed exactly the lock: every pin is the installed version."""
    wrong = {name: (version, metadata.version(name)) for name, version in _lock().items()
             if metadata.version(name) != version}
    assert not wrong, f"installed versions differ from requirements.lock (pinned, installed): {wrong}"
