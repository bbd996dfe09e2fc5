"""`apap-mi demo`: deform the shipped sample (a 2D table whose top is dragged up) with the embedded
prior, and the ARAP baseline on the same edit, into one folder."""

from __future__ import annotations

import argparse
import time
from importlib import resources
from pathlib import Path

SAMPLE = "table_2d"


def sample_dir() -> Path:
    return Path(str(resources.files("apap_mi") / "data" / "samples" / SAMPLE))


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the shipped sample", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    from apap_mi.options import DEFAULT_PRIOR, EMBEDDED_PRIORS
    from apap_mi.presets import preset

    p.add_argument("--prior", choices=(*EMBEDDED_PRIORS, "none"), default=DEFAULT_PRIOR,
                   help=f"default: {DEFAULT_PRIOR}, the default prior of `apap-mi deform`")
    sample = preset(DEFAULT_PRIOR, "2d")  # the sample is a 2D mesh
    p.add_argument("--iters-first", type=int, help=f"M (preset: {sample.iters_first})")
    p.add_argument("--iters-second", type=int, help=f"N (preset: {sample.iters_second})")
    p.add_argument("--lora-steps", type=int, help=f"LoRA steps (preset: {sample.lora_steps})")
    p.add_argument("--seed", type=int, help="seed of every random choice (default: DeformConfig's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from apap_mi.baselines import run_arap_to_folder
    from apap_mi.commands.deform import gate_line
    from apap_mi.config import DeformConfig
    from apap_mi.deform import deform
    from apap_mi.edit import read_edit_json
    from apap_mi.geometry import load_mesh

    src = sample_dir()
    mesh = load_mesh(src / "mesh.obj")
    edit = read_edit_json(src / "edit.json", mesh)
    overrides = {k: v for k, v in (("iters_first", args.iters_first), ("iters_second", args.iters_second),
                                   ("lora_steps", args.lora_steps), ("seed", args.seed)) if v is not None}
    config = DeformConfig(prior=args.prior, **overrides)
    print(f"[apap-mi demo] {mesh.name}: {len(mesh.V)} vertices, {len(mesh.F)} faces, prior '{args.prior}'")
    t0 = time.perf_counter()
    result = deform(mesh, edit, config, out_dir=args.out)
    line = gate_line(result.safeguards)  # where the gate skipped the SecondStage, deform has warned
    if line:
        print(line)
    _, arap = run_arap_to_folder(mesh, edit, args.out / "arap", resolution=result.config.picture_resolution)
    print(
        f"[apap-mi demo] done in {time.perf_counter() - t0:.0f} s. Handle error (normalised units): "
        f"APAP {result.handle_error_after:.4f}, ARAP {arap['handle_error_after']:.4f}, before {result.handle_error_before:.4f}\n"
        f"  look at {args.out / 'summary.png'} (source | APAP), {args.out / 'arap' / 'summary.png'} (ARAP),\n"
        f"  {args.out / 'optim.gif'} (the optimisation), {args.out / 'loss.png'}, {args.out / 'report.json'}"
    )
    return 0
