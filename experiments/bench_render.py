"""Forward + backward time of one renderer iteration, silhouette-correct integrator vs plain `direct`.

A ~5k-face textured sphere (lat-long UVs with a seam) is rendered from the '3d' rig at 128^2, 256^2
and 512^2 with spp 4, as the optimiser calls it: new positions, seed and random background colour
every iteration, a scalar loss on the image, one backward pass. The first iterations (kernel
compilation) are excluded; the median of the timed ones is reported, as wall-clock seconds and as
process CPU seconds (the machine may be shared: the load average is recorded with each row).

    .venv/bin/python experiments/bench_render.py [--iters 5] [--resolutions 128 256 512]

Prints a table and writes experiments/results/bench_render.json. Goals (issue): silhouette-correct
gradients cost at most 3x the plain integrator; a 256^2 iteration under 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import apap_mi  # noqa: F401  (libLLVM before drjit)
from apap_mi.geometry.mesh import Mesh
from apap_mi.render import DEFAULT_INTEGRATOR, Renderer

PLAIN = "direct"
RESULTS = Path(__file__).resolve().parent / "results" / "bench_render.json"


def uv_sphere(n_lat: int = 50, n_lon: int = 50, radius: float = 0.5) -> Mesh:
    """Lat-long sphere, 2 * n_lon * (n_lat - 1) faces, UVs with a seam at longitude 0 and a
    checker texture."""
    V = [[0.0, radius, 0.0]]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            V.append([radius * np.sin(th) * np.sin(ph), radius * np.cos(th), radius * np.sin(th) * np.cos(ph)])
    V.append([0.0, -radius, 0.0])
    V = np.array(V)

    def vid(i, j):
        return 0 if i == 0 else len(V) - 1 if i == n_lat else 1 + (i - 1) * n_lon + j % n_lon

    def tid(i, j):
        return i * (n_lon + 1) + j

    TC = np.array([[j / n_lon, 1.0 - i / n_lat] for i in range(n_lat + 1) for j in range(n_lon + 1)])
    F, FTC = [], []
    for i in range(n_lat):
        for j in range(n_lon):
            quad = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
            for tri in ([0, 1, 3], [1, 2, 3]):
                if (i == 0 and tri == [0, 1, 3]) or (i == n_lat - 1 and tri == [1, 2, 3]):
                    continue  # degenerate at the poles
                F.append([vid(*quad[k]) for k in tri])
                FTC.append([tid(*quad[k]) for k in tri])
    y, x = np.mgrid[0:256, 0:256]
    c = ((x // 32 + y // 32) % 2).astype(np.float32)
    texture = np.stack([0.2 + 0.7 * c, 0.3 + 0.4 * y / 256, 0.9 - 0.6 * c], -1).astype(np.float32)
    return Mesh(V=V, F=np.array(F), TC=TC, FTC=np.array(FTC), texture=texture, name="uv_sphere")


def time_iterations(renderer: Renderer, V0: torch.Tensor, iters: int, warmup: int,
                    need_mask: bool) -> tuple[list[float], list[float]]:
    """Wall-clock and process CPU seconds of each timed iteration. The machine is shared: the CPU time
    (all threads of this process) does not grow when other processes take cores away."""
    rng = np.random.default_rng(0)
    weights = torch.rand(renderer.resolution, renderer.resolution, 3, generator=torch.Generator().manual_seed(0))
    wall, cpu = [], []
    for it in range(warmup + iters):
        V = (V0 * (1.0 + 0.02 * rng.standard_normal())).requires_grad_()
        t0, c0 = time.perf_counter(), time.process_time()
        rgb, mask = renderer(V, view=it % renderer.num_views, seed=it, background=tuple(rng.random(3)),
                             need_mask=need_mask)
        loss = (rgb * weights).mean() + (mask.mean() if mask is not None else 0.0)
        loss.backward()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall[warmup:], cpu[warmup:]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[128, 256, 512])
    parser.add_argument("--integrators", nargs="+", default=[DEFAULT_INTEGRATOR, "prb_projective", PLAIN])
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=4, help="untimed iterations (one per view compiles)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    mesh = uv_sphere()
    V0 = torch.tensor(mesh.V)
    rows = []
    for res in args.resolutions:
        for integrator in args.integrators:
            for need_mask in (False, True):
                renderer = Renderer(mesh, "3d", resolution=res, spp=args.spp, integrator=integrator)
                load = os.getloadavg()[0]
                wall, cpu = time_iterations(renderer, V0, args.iters, args.warmup, need_mask)
                rows.append({"resolution": res, "integrator": integrator, "mask": need_mask,
                             "median_s": statistics.median(wall), "median_cpu_s": statistics.median(cpu),
                             "times_s": wall, "cpu_s": cpu, "load_average_1min": load})
                print(f"{res:4d}^2  {integrator:18s} mask={str(need_mask):5s}  {statistics.median(wall):.3f} s "
                      f"(cpu {statistics.median(cpu):.3f} s, load {load:.1f})", flush=True)
                del renderer

    def median(res, integrator, mask, key="median_s"):
        return next(r[key] for r in rows if (r["resolution"], r["integrator"], r["mask"]) == (res, integrator, mask))

    print(f"\nforward+backward per iteration (median of {args.iters}), {len(mesh.F)} faces, spp {args.spp}, "
          f"{os.cpu_count()} CPU threads, load average {os.getloadavg()[0]:.1f}")
    head = " res  | " + " | ".join(f"{i} (+mask)" for i in args.integrators) + f" | ratio {DEFAULT_INTEGRATOR}/{PLAIN}"
    print(head)
    print("-" * len(head))
    summary = []
    for res in args.resolutions:
        cells = [f"{median(res, i, False):.3f} ({median(res, i, True):.3f})" for i in args.integrators]
        ratio = median(res, DEFAULT_INTEGRATOR, False) / median(res, PLAIN, False)
        ratio_mask = median(res, DEFAULT_INTEGRATOR, True) / median(res, PLAIN, True)
        ratio_cpu = median(res, DEFAULT_INTEGRATOR, False, "median_cpu_s") / median(res, PLAIN, False, "median_cpu_s")
        summary.append({"resolution": res, "ratio": ratio, "ratio_with_mask": ratio_mask, "ratio_cpu": ratio_cpu})
        print(f" {res:4d} | " + " | ".join(cells) + f" | {ratio:.2f} ({ratio_mask:.2f}), cpu time {ratio_cpu:.2f}")
    goal_ratio = all(s["ratio"] <= 3.0 for s in summary)
    goal_256 = median(256, DEFAULT_INTEGRATOR, False) < 0.5 if 256 in args.resolutions else None
    print(f"\ngoal: ratio <= 3 at every resolution: {goal_ratio}; 256^2 iteration < 0.5 s: {goal_256}")

    import drjit as dr
    import mitsuba as mi

    result = {
        "command": "python experiments/bench_render.py " + " ".join(argv or []),
        "mesh": {"name": mesh.name, "faces": int(len(mesh.F)), "vertices": int(len(mesh.V))},
        "spp": args.spp, "iters": args.iters, "warmup": args.warmup, "views": "3d rig, cycled",
        "machine": {"cpu_threads": os.cpu_count(), "load_average_1min_at_end": os.getloadavg()[0],
                    "platform": platform.platform(), "mitsuba": mi.__version__, "drjit": dr.__version__,
                    "llvm": ".".join(map(str, dr.detail.llvm_version())), "torch": torch.__version__},
        "rows": rows, "summary": summary,
        "goals": {"ratio_at_most_3": goal_ratio, "iteration_256_under_0.5s": goal_256},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
