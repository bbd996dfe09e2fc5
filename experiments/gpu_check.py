"""One prepared check for a machine with an NVIDIA GPU: a 3D edit end to end on ``cuda_ad_rgb`` with
``--device cuda``, printing the time per iteration part. Never a dependency of the tests.

The case is ``bench_scale.py``'s largest (an ellipsoid of 163,842 vertices, its top vertex moved up,
the embedded prior under the object name 'vase' so that the SecondStage runs), with the preset's
M = 300 and N = 1000 iterations unless ``--iters-second`` caps N. A time limit (``--limit``, default
420 s) stops the run at an iteration boundary through ``deform``'s ``on_iteration`` and the timings so
far are printed, so the whole script stays within about 8 minutes whatever the card.

    python experiments/gpu_check.py [--subdivisions 7] [--iters-second 1000] [--limit 420]

Prints one JSON line per stage and a summary; writes nothing but a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--subdivisions", type=int, default=7, help="icosphere subdivisions (7: 163,842 vertices)")
    p.add_argument("--iters-second", type=int, default=None, help="SecondStage iterations (default: the preset's)")
    p.add_argument("--limit", type=float, default=420.0, help="seconds after which the run stops at an iteration")
    args = p.parse_args(argv)

    import numpy as np
    import torch

    import apap_mi  # noqa: F401  (libLLVM before drjit)
    import mitsuba as mi
    from apap_mi.deform import DeformConfig, StopRequested, deform
    from experiments.bench_scale import scale_case

    print(json.dumps({"torch": torch.__version__, "cuda": torch.cuda.is_available(),
                      "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
                      "mitsuba_variants": mi.variants()}), flush=True)
    if not torch.cuda.is_available() or "cuda_ad_rgb" not in mi.variants():
        print("no CUDA device or no cuda_ad_rgb variant: nothing to check here")
        return 1

    mesh, edit = scale_case(args.subdivisions)
    overrides = {} if args.iters_second is None else {"iters_second": args.iters_second}
    config = DeformConfig(prior="tiny", object_name="vase", device="cuda", **overrides)

    t0 = time.perf_counter()
    marks: dict[int, list[float]] = {1: [], 2: []}

    def on_iteration(stage: int, iteration: int, V) -> bool:
        marks[stage].append(time.perf_counter())
        return time.perf_counter() - t0 > args.limit

    with tempfile.TemporaryDirectory(prefix="apap_gpu_check_") as tmp:
        stopped = False
        try:
            result = deform(mesh, edit, config, out_dir=tmp, progress=False, on_iteration=on_iteration)
            seconds = result.seconds
        except StopRequested:
            stopped = True
            state = torch.load(Path(tmp) / "state.pt", weights_only=False)
            seconds = state.get("seconds", {})
    wall = time.perf_counter() - t0
    for stage in (1, 2):
        ts = np.diff(marks[stage]) if len(marks[stage]) > 1 else np.array([])
        parts = seconds.get(f"stage{stage}", {})
        n = len(marks[stage])
        print(json.dumps({"stage": stage, "iterations": n,
                          "median_s_per_iteration": float(np.median(ts)) if len(ts) else None,
                          "parts_s_per_iteration": {k: v / n for k, v in parts.items() if n and k != "total"}}), flush=True)
    print(json.dumps({"vertices": len(mesh.V), "wall_s": wall, "stopped_at_limit": stopped}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
