"""Command line: `apap-mi <command> ...`. Each command lives in the module that owns its work."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="apap-mi", description="As-Plausible-As-Possible mesh deformation on Mitsuba 3")
    sub = parser.add_subparsers(dest="command", required=True)
    # Each module adds its own subcommand; keep one line per command here.
    from apap_mi import commands

    commands.add_all(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
