"""Choose a libLLVM that Dr.Jit's LLVM backend can use, before drjit is imported.

Dr.Jit 1.5 emits ``llvm.minimum``/``llvm.maximum``; the x86 backend of LLVM <= 15 aborts on them
("LLVM ERROR: Cannot select ... fminimum"). Dr.Jit reads ``DRJIT_LIBLLVM_PATH`` once, when it
initialises, so the choice has to be made in ``os.environ`` before ``import drjit``.
"""

from __future__ import annotations

import glob
import os
import re
import sys
from collections.abc import Iterable, MutableMapping

from apap_mi.errors import UserError

MIN_LLVM_MAJOR = 16
ENV_VAR = "DRJIT_LIBLLVM_PATH"
DEFAULT_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
)
# libLLVM-14.0.6.so.1, libLLVM-15.so, libLLVM.so.19.1 (Debian 12 names), libLLVM.so.18.1 ...
_NAME = re.compile(r"^libLLVM(?:-(\d+)(?:\.(\d+))?(?:\.(\d+))?)?(?:git)?\.so(?:\.(\d+)(?:\.(\d+))?(?:\.(\d+))?)?$")

INSTALL_HINT = (
    "apap_mi needs libLLVM >= {min} for Dr.Jit's llvm backend (LLVM 15 and older abort with "
    "'Cannot select fminimum'). Install one, e.g. on Debian/Ubuntu: `sudo apt-get install libllvm19`, "
    "or point {env} at a libLLVM.so of version >= {min}."
).format(min=MIN_LLVM_MAJOR, env=ENV_VAR)


class LLVMNotFoundError(UserError, ImportError):
    """No libLLVM usable by Dr.Jit was found on this system."""


def llvm_version(path: str) -> tuple[int, ...] | None:
    """Version encoded in a libLLVM file name, e.g. ``libLLVM.so.19.1`` -> (19, 1)."""
    m = _NAME.match(os.path.basename(path))
    if m is None:
        return None
    # the version in the name (libLLVM-15.so.1) wins over the soname version (libLLVM.so.19.1)
    name_part, so_part = m.groups()[:3], m.groups()[3:]
    parts = [int(g) for g in (name_part if name_part[0] is not None else so_part) if g is not None]
    return tuple(parts) if parts else None


def find_libllvm(dirs: Iterable[str] = DEFAULT_DIRS, min_major: int = MIN_LLVM_MAJOR) -> str | None:
    """Newest libLLVM shared library with major version >= ``min_major`` in ``dirs``, or None."""
    best: tuple[tuple[int, ...], str] | None = None
    for d in dirs:
        for path in glob.glob(os.path.join(d, "libLLVM*.so*")):
            version = llvm_version(path)
            if version is None or version[0] < min_major or not os.path.isfile(path):
                continue
            # Prefer the real file over symlinks of the same version (stable choice).
            key = (version, 0 if os.path.islink(path) else 1)
            if best is None or key > best[0]:
                best = (key, os.path.realpath(path))
    return None if best is None else best[1]


def configure_libllvm(
    environ: MutableMapping[str, str] = os.environ,
    dirs: Iterable[str] = DEFAULT_DIRS,
    platform: str = sys.platform,
) -> str | None:
    """Set ``DRJIT_LIBLLVM_PATH`` to the newest suitable libLLVM unless the user already set it.

    Returns the path in use (None on platforms where Dr.Jit finds LLVM by itself). Raises
    :class:`LLVMNotFoundError` with installation instructions on Linux when none is found.
    """
    if environ.get(ENV_VAR):
        if not os.path.isfile(environ[ENV_VAR]):
            raise LLVMNotFoundError(f"{ENV_VAR}={environ[ENV_VAR]} is not a file. " + INSTALL_HINT)
        return environ[ENV_VAR]
    if not platform.startswith("linux"):
        return None
    path = find_libllvm(dirs)
    if path is None:
        raise LLVMNotFoundError(INSTALL_HINT)
    environ[ENV_VAR] = path
    return path


def require_libllvm() -> None:
    """Raise :class:`LLVMNotFoundError` (with instructions) before Dr.Jit's LLVM backend is first used.

    ``import apap_mi`` configures the library quietly, so that commands needing no renderer run and the
    command line reports a missing LLVM as one line; this is where the absence surfaces.
    """
    configure_libllvm()
