"""The embedded prior's denoiser call, as the SecondStage makes it: memory format and threads side by side.

Each SecondStage iteration calls the UNet once, on a batch of 2 K B images for SDS (K draws, B views, the
conditional and unconditional halves of CFG) and 4 K B for the delta denoising score (the source's render
beside the mesh's). This times that call with the shipped weights and a rank-16 LoRA on the attention
projections (as after the instance adaptation), without gradients, for

- the weights in torch's contiguous layout (NCHW) and in channels_last (what ``TinyPrior`` keeps), and
- 1 and 2 torch threads (``DeformConfig.torch_threads``),

interleaved, repeat by repeat, so that a shared machine slows every variant alike. Each cell is the median
over repeats of the mean over ``--calls`` calls; ratios are against contiguous, 1 thread, in the same run.

    python experiments/bench_embedded_unet.py                  # batches 2, 4, 8; 5 repeats of 20 calls
    python experiments/bench_embedded_unet.py --from-json experiments/results/bench_embedded_unet.json

Writes ``bench_embedded_unet.{md,json}`` into ``--out``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402
from experiments.common import Column  # noqa: E402

BATCHES = {2: "SDS, 1 draw", 4: "DDS, 1 draw (the 2D default)", 8: "DDS, 2 draws"}
LAYOUTS = ("contiguous", "channels_last")
THREADS = (1, 2)


def measure(batches: list[int], repeats: int, calls: int) -> list[dict]:
    """One row per (batch, layout, threads): the mean seconds per call of each repeat."""
    import torch

    from apap_mi.prior import lora
    from apap_mi.prior.tiny import TinyPrior

    prior = TinyPrior(category="table")
    lora.inject_lora(prior.unet, rank=16, generator=torch.Generator().manual_seed(0))
    nets = {"channels_last": prior.unet,
            "contiguous": copy.deepcopy(prior.unet).to(memory_format=torch.contiguous_format)}
    S, null = prior.image_size, prior.config.null_class
    before = torch.get_num_threads()
    times: dict[tuple, list[float]] = {}
    try:
        for _ in range(repeats):
            for B in batches:
                gen = torch.Generator().manual_seed(B)
                x = torch.randn(B, 3, S, S, generator=gen)
                t = torch.randint(20, 500, (B,), generator=gen)
                labels = torch.tensor([0] * (B // 2) + [null] * (B - B // 2))
                for layout in LAYOUTS:
                    xx = x.contiguous(memory_format=torch.channels_last) if layout == "channels_last" else x
                    for threads in THREADS:
                        torch.set_num_threads(threads)
                        with torch.no_grad():
                            nets[layout](xx, t, class_labels=labels)  # warm-up of this shape
                            t0 = time.perf_counter()
                            for _ in range(calls):
                                nets[layout](xx, t, class_labels=labels)
                        times.setdefault((B, layout, threads), []).append((time.perf_counter() - t0) / calls)
    finally:
        torch.set_num_threads(before)
    return [{"batch": B, "use": BATCHES.get(B, ""), "layout": layout, "threads": threads, "seconds": times[(B, layout, threads)]}
            for B in batches for layout in LAYOUTS for threads in THREADS]


def table_rows(rows: list[dict]) -> list[dict]:
    """Medians, and each one's ratio to the contiguous 1-thread call of the same batch."""
    median = {(r["batch"], r["layout"], r["threads"]): float(np.median(r["seconds"])) for r in rows}
    return [{"batch": r["batch"], "use": r["use"], "layout": r["layout"], "threads": r["threads"],
             "ms": 1e3 * median[(r["batch"], r["layout"], r["threads"])],
             "ratio": median[(r["batch"], r["layout"], r["threads"])] / median[(r["batch"], "contiguous", 1)]}
            for r in rows]


COLUMNS = [Column("batch", "UNet batch", "{}"), Column("use", "in the SecondStage", "{}"),
           Column("layout", "weights", "{}"), Column("threads", "torch threads", "{}"),
           Column("ms", "ms / call (median)", "{:.1f}"), Column("ratio", "time / (contiguous, 1 thread)", "{:.2f}")]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, nargs="+", default=sorted(BATCHES))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--calls", type=int, default=20, help="calls per measurement (default 20)")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    common.add_from_json_argument(p)
    args = p.parse_args(argv)
    if args.from_json:
        data, stem = common.stored_data(args.from_json, args.out)
    else:
        if min(args.batches) < 1 or args.repeats < 1 or args.calls < 1:
            raise SystemExit("error: --batches, --repeats and --calls must be at least 1")
        data = {"runs": measure(args.batches, args.repeats, args.calls), "repeats": args.repeats,
                "calls": args.calls, "machine": common.machine()}
        stem = args.out / "bench_embedded_unet"
    m = data["machine"]
    notes = (f"- The shipped weights with a rank-16 LoRA on the attention projections, no gradients; {data['repeats']} "
             f"repeats of {data['calls']} calls each, all variants interleaved in one process.\n"
             f"- Machine: {m['processor']}, {m['cpus']} CPUs, torch {m['torch']}; other processes may share the CPUs.")
    rows = table_rows(data["runs"])
    sections = [("", common.markdown_table(rows, COLUMNS)), ("Notes", notes)]
    written = common.write_report(stem, "Benchmark: the embedded prior's denoiser call", sections,
                                  {"rows": rows, **data})
    print(sections[0][1])
    print("[experiments] wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
