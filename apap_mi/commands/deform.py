"""`apap-mi deform`: Alg. 1 on one mesh and edit."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING

from apap_mi.commands._common import add_mesh_and_edit, load_inputs
from apap_mi.errors import UserError

if TYPE_CHECKING:
    from apap_mi.trust import Safeguards


def add_parser(sub) -> None:
    p = sub.add_parser("deform", help="deform a mesh As-Plausible-As-Possible", description=__doc__)
    add_mesh_and_edit(p, optional=True)
    add_config_arguments(p)
    p.add_argument("--resume", metavar="DIR", type=Path,
                   help="continue the interrupted run in DIR from its state.pt (mesh, edit and settings are "
                        "read from DIR/command.json)")
    p.set_defaults(func=run)


FROM_OTHER_FLAGS = ("object_name",)
"""DeformConfig fields set through a flag of the mesh and edit group (``--object``)."""


def add_config_arguments(p: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """One flag per :class:`DeformConfig` field, with the field's docstring as help; no default restated.

    Every flag defaults to None (left out: the config's own default or its preset applies). A bool
    field that is True by default becomes ``--no-NAME``, one that is False ``--NAME``, one that is
    None ``--NAME/--no-NAME``.
    """
    from apap_mi.config import DeformConfig, field_docs

    g = p.add_argument_group("optimisation (defaults: the paper's; presets in apap_mi.presets)")
    docs = field_docs(DeformConfig)
    for f in dataclasses.fields(DeformConfig):
        if f.name in FROM_OTHER_FLAGS or f.name in skip:
            continue
        _add_field_flag(g, f, docs.get(f.name, ""))


def _add_field_flag(g, f: dataclasses.Field, doc: str) -> None:
    from apap_mi.config import CHOICES, field_kind, flag_name
    from apap_mi.presets import FIELDS as PRESET_FIELDS
    from apap_mi.presets import describe

    flag = flag_name(f.name)
    kind = field_kind(f)
    if f.name in PRESET_FIELDS:
        default = f"preset: {describe(f.name)}"
    elif f.default is None:
        default = None
    else:
        default = f"default: {f.default}"
    text = (doc + (f" ({default})" if default else "")).replace("%", "%%")
    if kind == "bool":
        if f.default is True:
            g.add_argument("--no-" + flag[2:], dest=f.name, action="store_const", const=False,
                           default=None, help="turn off: " + doc)
        elif f.default is False:
            g.add_argument(flag, dest=f.name, action="store_const", const=True, default=None, help=text)
        else:
            g.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=text)
        return
    types = {"int": int, "float": float, "str": str}
    if kind not in types:
        raise TypeError(f"DeformConfig.{f.name}: no command-line type for {f.type!r}")
    g.add_argument(flag, dest=f.name, type=types[kind], choices=CHOICES.get(f.name), default=None, help=text)


def given_config_fields(args: argparse.Namespace) -> dict:
    """{DeformConfig field: value} of the config flags that were given (left-out flags are None)."""
    from apap_mi.config import DeformConfig

    names = {f.name for f in dataclasses.fields(DeformConfig)}
    return {k: v for k, v in vars(args).items() if k in names and v is not None}


def config_from_args(args: argparse.Namespace):
    """The DeformConfig of the flags that were given (the others keep the config's defaults)."""
    from apap_mi.config import DeformConfig

    return DeformConfig(**given_config_fields(args))


COMMAND_FILE = "command.json"
_INPUT_KEYS = ("mesh", "edit", "handles", "anchors", "object_name")


def command_record(args: argparse.Namespace) -> dict:
    """The inputs and settings of a run as OUT/command.json keeps them (paths absolute)."""
    record = {k: (str(Path(v).resolve()) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k not in ("func", "resume", "out", "command")}
    if getattr(args, "lora_dir", None) is not None:  # a folder, so --resume from elsewhere finds it
        record["lora_dir"] = str(Path(args.lora_dir).resolve())
    return record


def _remember_command(args: argparse.Namespace) -> None:
    """Write the inputs and settings of this run to OUT/command.json, so `--resume OUT` needs nothing else."""
    from apap_mi.outputs import atomic_write_json

    atomic_write_json(args.out / COMMAND_FILE, command_record(args))


def _restore_command(args: argparse.Namespace) -> argparse.Namespace:
    path = args.resume / COMMAND_FILE
    if not args.resume.is_dir():
        raise UserError(f"--resume {args.resume}: no such folder; give the --out folder of an interrupted run")
    if not path.is_file():
        raise UserError(f"--resume {args.resume} is not a run folder: {path} not found "
                        "(--resume continues a run that `apap-mi deform --out DIR` started)")
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"--resume {args.resume}: {path} is damaged ({exc}); start the run again without --resume")
    for k, v in saved.items():
        if k in _INPUT_KEYS and v is not None:
            v = Path(v) if k != "object_name" else v
        setattr(args, k, v)
    args.out = args.resume
    return args


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass  # it holds something (e.g. a LoRA cache): keep it


def run(args: argparse.Namespace, on_iteration=None) -> int:
    """The command; ``on_iteration`` goes to :func:`apap_mi.deform.deform` (``apap-mi batch`` uses it)."""
    resume = args.resume is not None
    if resume:
        args = _restore_command(args)
    elif args.mesh is None or args.out is None:
        raise UserError("give MESH and --out DIR (or --resume DIR to continue a run)")
    config = config_from_args(args).validate()  # bad flag values fail before any file is read
    mesh, edit = load_inputs(args)
    from apap_mi.deform import deform  # torch: only once the inputs are known to be good

    new_folder = not args.out.exists()
    args.out.mkdir(parents=True, exist_ok=True)
    if not resume:
        _remember_command(args)
    try:
        result = deform(mesh, edit, config, out_dir=args.out, resume=resume, on_iteration=on_iteration)
    except KeyboardInterrupt:
        print(f"\n[apap-mi] interrupted; continue with: apap-mi deform --resume {args.out}")
        return 130
    except UserError:
        if new_folder and not resume:  # leave no half-made run folder behind
            (args.out / COMMAND_FILE).unlink(missing_ok=True)
            _remove_if_empty(args.out)
        raise
    line = gate_line(result.safeguards)
    if line:
        print(line)
    print(
        f"[apap-mi] handle error {result.handle_error_before:.4f} -> {result.handle_error_after:.4f} "
        f"(normalised units); wrote {args.out}/deformed.obj, report.json, summary.png"
    )
    return 0


def gate_line(safeguards: Safeguards) -> str | None:
    """What the SecondStage's gate decided, where it let the stage run (a skip is already a warning)."""
    gate = safeguards.gate
    if gate is None or not gate.runs_second_stage:
        return None
    return (f"[apap-mi] the SecondStage ran: the prior's denoising error of the L_h result is {gate.gap:+.1%} "
            f"against the source's (--min-prior-gap {gate.min_gap:g})")
