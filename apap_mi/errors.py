"""Errors a user can cause (bad input, missing files or models): the CLI prints their message and exits 2.

Each module keeps its own error class (``MeshError``, ``EditError``, ...), which also derives from
:class:`UserError`; the command line catches ``UserError`` alone, so an internal bug still shows its
traceback. A message names the problem and how to fix it, in one sentence or two.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """A problem with the user's input or environment; the message names the problem and the fix."""


class InputFileError(UserError, FileNotFoundError):
    """An input file that is missing, is a folder, or cannot be read."""


class ConfigError(UserError, ValueError):
    """A setting outside its valid range (negative iterations, resolution 0, unknown name...)."""


def readable_file(path: str | Path, what: str) -> Path:
    """``path`` as a Path if it is a readable file, else :class:`InputFileError` naming ``what`` it is."""
    path = Path(path)
    if path.is_dir():
        raise InputFileError(f"{what} {path} is a folder; give the file inside it")
    if not path.is_file():
        where = "" if path.is_absolute() else f" (relative paths start at {Path.cwd()})"
        raise InputFileError(f"{what} not found: {path}{where}; check the path")
    try:
        with open(path, "rb") as f:
            f.read(1)
    except OSError as exc:
        raise InputFileError(f"{what} {path} cannot be read ({exc.strerror}); check its permissions") from exc
    return path
