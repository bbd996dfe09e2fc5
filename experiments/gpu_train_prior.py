"""One bounded training run of a larger embedded prior where an NVIDIA GPU is at hand (never a dependency).

The embedded prior's validation plausibility still rises with its training compute
(``results/prior_scaling.md``), and a larger, 64 px model needs more of it than these CPUs give in a
day. This script runs ``apap-mi train-prior`` on ``--device cuda`` for at most ``--minutes`` (the
training pauses itself at the first checkpoint past that, resumable), with the model and data of the
next candidate:

- 64 px, UNet widths 32,64,128,192 (7.05 M parameters, 28 MB of float32 weights: under the 40 MB that
  may ship), 160 training samples per family in every view of both rigs (2D side view and the four 3D
  views), rendered once into ``--out`` (``data_*.npz``);
- a 20000-step cosine schedule of batches of 64, a checkpoint every 500 steps and the EMA weights of
  every 2000th kept (``--out/steps/STEP/``, for the scaling curve: ``prior_scaling.py --train-dir``).

On the device machine, write into the folder that comes back:

    python experiments/gpu_train_prior.py --out "$OUT/prior64" --minutes 8

and continue it anywhere (a GPU again, or these CPUs, slower) with the same command and ``--resume``
implied: a folder that holds ``checkpoint.pt`` is continued, never restarted. ``--device cpu --steps 2
--train-per-category 1 --heldout-per-category 1`` runs the same path in a few minutes on a CPU.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

MODEL = ["--image-size", "64", "--channels", "32,64,128,192"]
"""The candidate model: 64 px, 2.6x the shipped model's parameters."""


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="training folder (continued if it holds checkpoint.pt)")
    p.add_argument("--minutes", type=float, default=8.0, help="pause after this many minutes (default 8)")
    p.add_argument("--device", default="cuda", help="torch device (default cuda)")
    p.add_argument("--threads", type=int, default=8, help="torch CPU threads for the data renders (default 8)")
    p.add_argument("--steps", type=int, default=20000, help="length of the schedule (default 20000)")
    p.add_argument("--train-per-category", type=int, default=160, help="training samples per family (default 160)")
    p.add_argument("--heldout-per-category", type=int, default=8, help="held-out samples per family (default 8)")
    return p.parse_args(argv)


def command(args) -> list[str]:
    """The ``apap-mi train-prior`` command line of this run (with --resume where a checkpoint exists)."""
    every = min(500, args.steps)  # checkpoints (a short CPU try: one at its end)
    keep = 2000 if args.steps >= 2000 else every
    cmd = [sys.executable, "-m", "apap_mi.cli", "train-prior", "--out", str(args.out), "--device", args.device,
           "--threads", str(args.threads), "--time-limit", str(args.minutes), "--no-progress",
           "--steps", str(args.steps), "--batch-size", "64", "--checkpoint-every", str(every),
           "--keep-every", str(keep),
           "--train-per-category", str(args.train_per_category),
           "--heldout-per-category", str(args.heldout_per_category), "--kinds", "2d,3d", *MODEL]
    if (args.out / "checkpoint.pt").is_file():
        cmd.append("--resume")
    return cmd


def main(argv=None) -> int:
    args = parse(argv)
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print("error: no CUDA device here; this script is for a machine with an NVIDIA GPU "
                  "(--device cpu runs the same path, slowly)", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    cmd = command(args)
    print("[gpu_train_prior]", " ".join(cmd[2:]), flush=True)
    code = subprocess.call(cmd)
    print(f"[gpu_train_prior] exit {code}; the folder {args.out} continues with the same command", flush=True)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
