"""Command line: `apap-mi <command> ...`. Each command lives in the module that owns its work.

One error path: a problem the user can fix (a :class:`apap_mi.errors.UserError`, or a flag that argparse
rejects) prints one line ``apap-mi: error: ...`` on stderr and exits 2; ``--debug`` or
``APAP_MI_DEBUG=1`` shows the traceback instead. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

from apap_mi.errors import UserError

EXIT_USAGE = 2
"""Exit status of a user error (argparse's own for a bad command line)."""

DEBUG_ENV = "APAP_MI_DEBUG"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line error (the usage stays one `--help` away)."""

    def error(self, message: str):
        print_error(f"{message} (see `{self.prog} --help`)")
        raise SystemExit(EXIT_USAGE)


def print_error(message: str) -> None:
    """Print ``message`` as one ``apap-mi: error:`` line on stderr."""
    print("apap-mi: error: " + " ".join(str(message).split()), file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="apap-mi", description="As-Plausible-As-Possible mesh deformation on Mitsuba 3")
    parser.add_argument("--debug", action="store_true",
                        help=f"show the Python traceback of an error (anywhere on the line; also {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", required=True)
    # Each module adds its own subcommand; keep one line per command here.
    from apap_mi import commands

    commands.add_all(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    args = build_parser().parse_args([a for a in argv if a != "--debug"])
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        if debug:
            raise
        print_error(exc)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
