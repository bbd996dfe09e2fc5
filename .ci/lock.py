"""Write or compare requirements.lock: the exact versions of every package the test suite passed with.

    python .ci/lock.py write requirements.lock VENV_PYTHON   # freeze that venv into the lock
    python .ci/lock.py diff  requirements.lock VENV_PYTHON   # what that venv has that the lock does not

torch is left out of the lock: `make setup` installs it first from TORCH_SPEC (the CPU wheel), so pip
never resolves it to a multi-GB CUDA build; pip is left out because each venv brings its own.
setuptools stays in: apap_mi is installed without build isolation, so its build backend is locked too.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path

UNLOCKED = {"pip", "torch", "apap-mi", "apap_mi"}


def freeze(python: str) -> dict[str, str]:
    """{name: version} of the packages installed in ``python``'s environment, editable installs left out."""
    out = subprocess.run([python, "-m", "pip", "freeze", "--all", "--exclude-editable", "--disable-pip-version-check"],
                         check=True, capture_output=True, text=True).stdout
    pins = {}
    for line in out.splitlines():
        if "==" not in line or line.startswith("#"):
            raise SystemExit(f"lock.py: cannot lock {line!r}: install it from an index, not from a path or URL")
        name, version = line.split("==", 1)
        if name.lower() not in UNLOCKED:
            pins[name] = version
    return pins


def read_lock(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==", 1)
            pins[name] = version
    return pins


def write(lock: Path, python: str) -> None:
    pins = freeze(python)
    version = subprocess.run([python, "-c", "import platform; print(platform.python_version())"],
                             check=True, capture_output=True, text=True).stdout.strip()
    header = [
        "# The exact versions `make test` passed with (all transitive packages). Made by `make lock`:",
        "# a fresh venv resolved from pyproject.toml's ranges, then frozen. torch is installed first by",
        "# `make setup` (TORCH_SPEC); pip is each venv's own.",
        f"# Python {version} on {platform.system()} {platform.machine()}.",
    ]
    lock.write_text("\n".join(header + [f"{n}=={v}" for n, v in sorted(pins.items(), key=lambda kv: kv[0].lower())]) + "\n")
    print(f"lock.py: wrote {lock} ({len(pins)} packages); now run `make test` and commit it")


def diff(lock: Path, python: str) -> None:
    old, new = read_lock(lock), freeze(python)
    norm = lambda d: {k.lower().replace("_", "-"): (k, v) for k, v in d.items()}  # noqa: E731
    o, n = norm(old), norm(new)
    changes = [f"  {n[k][0]}: {o[k][1] if k in o else '(new)'} -> {n[k][1] if k in n else '(gone)'}"
               for k in sorted(set(o) | set(n)) if (o.get(k) or (None, None))[1] != (n.get(k) or (None, None))[1]]
    print(f"lock.py: {len(changes)} package(s) differ from {lock}" + (":" if changes else ""))
    print("\n".join(changes))


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in ("write", "diff"):
        raise SystemExit(__doc__)
    {"write": write, "diff": diff}[sys.argv[1]](Path(sys.argv[2]), sys.argv[3])
