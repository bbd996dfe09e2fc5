"""`apap-mi deform`: Alg. 1 on one mesh and edit."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from apap_mi.commands._common import add_mesh_and_edit, load_inputs
from apap_mi.errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("deform", help="deform a mesh As-Plausible-As-Possible", description=__doc__)
    add_mesh_and_edit(p, optional=True)
    add_config_arguments(p)
    p.add_argument("--resume", metavar="DIR", type=Path,
                   help="continue the interrupted run in DIR from its state.pt (mesh, edit and settings are "
                        "read from DIR/command.json)")
    p.set_defaults(func=run)


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    from apap_mi.options import INITS, LOOKS, PRIORS, STAGES

    g = p.add_argument_group("optimisation (defaults: the paper's)")
    g.add_argument("--prior", choices=PRIORS, default="tiny", help="image prior (default: the embedded 'tiny')")
    g.add_argument("--model", help="Stable Diffusion model id or local diffusers folder (--prior sd)")
    g.add_argument("--dim", choices=("auto", "2d", "3d"), default="auto")
    g.add_argument("--init", choices=INITS, default="lh", help="FirstStage variant (Table 1 ablation)")
    g.add_argument("--stages", choices=STAGES, default="both", help="'first' = L_h only, 'second' = SecondStage only")
    g.add_argument("--no-lora", dest="lora", action="store_false", help="skip the instance adaptation")
    g.add_argument("--iters-first", type=int, help="M (default 300)")
    g.add_argument("--iters-second", type=int, help="N (default 700 for 2D, 1000 for 3D)")
    g.add_argument("--lora-steps", type=int, help="LoRA steps (default 60 for 2D, 200 for 3D)")
    g.add_argument("--lr", type=float, help="Adam learning rate of both stages (default 1e-3)")
    g.add_argument("--lr-second", type=float, help="Adam learning rate of the SecondStage (default: --lr)")
    g.add_argument("--sds-t-max", type=float,
                   help="upper end of the SDS timestep range, a fraction of the prior's steps (default: 0.98)")
    g.add_argument("--w-sds", type=float)
    g.add_argument("--w-h", type=float)
    g.add_argument("--look", choices=LOOKS, default="unlit",
                   help="renders the prior sees: 'unlit' (the paper's) or 'shaded' (for meshes without texture)")
    g.add_argument("--resolution", type=int, help="render resolution (default: the prior's preset)")
    g.add_argument("--spp", type=int)
    g.add_argument("--seed", type=int)
    g.add_argument("--device", help="torch device, e.g. cuda (also selects cuda_ad_rgb)")
    g.add_argument("--checkpoint-every", type=int)
    g.add_argument("--frame-every", type=int)
    g.add_argument("--picture-resolution", type=int, help="resolution of summary.png and optim.gif (default 256)")
    g.add_argument("--drop-floating", action="store_true", help="drop components without anchors instead of failing")
    g.add_argument("--deterministic", action="store_true", help="bitwise reproducible runs (Dr.Jit on one thread)")


def config_from_args(args: argparse.Namespace):
    from apap_mi.config import DeformConfig

    names = {f.name for f in dataclasses.fields(DeformConfig)}
    given = {k: v for k, v in vars(args).items() if k in names and v is not None}
    for flag in ("drop_floating", "deterministic"):
        if not given.get(flag):
            given.pop(flag, None)
    return DeformConfig(**given)


COMMAND_FILE = "command.json"
_INPUT_KEYS = ("mesh", "edit", "handles", "anchors", "object_name")


def _remember_command(args: argparse.Namespace) -> None:
    """Write the inputs and settings of this run to OUT/command.json, so `--resume OUT` needs nothing else."""
    from apap_mi.outputs import atomic_write_json

    record = {k: (str(Path(v).resolve()) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k not in ("func", "resume", "out", "command")}
    atomic_write_json(args.out / COMMAND_FILE, record)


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


def run(args: argparse.Namespace) -> int:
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
        result = deform(mesh, edit, config, out_dir=args.out, resume=resume)
    except KeyboardInterrupt:
        print(f"\n[apap-mi] interrupted; continue with: apap-mi deform --resume {args.out}")
        return 130
    except UserError:
        if new_folder and not resume:  # leave no half-made run folder behind
            (args.out / COMMAND_FILE).unlink(missing_ok=True)
            _remove_if_empty(args.out)
        raise
    print(
        f"[apap-mi] handle error {result.handle_error_before:.4f} -> {result.handle_error_after:.4f} "
        f"(normalised units); wrote {args.out}/deformed.obj, report.json, summary.png"
    )
    return 0
