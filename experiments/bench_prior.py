"""Time one SDS step and one LoRA step of the Stable Diffusion prior, with random weights.

Configurations: 'tiny' (the test pipeline: 32x32 images, 16x16 latents) and 'sd21' (the layer sizes of
stabilityai/stable-diffusion-2-1-base: 512x512 images, 64x64 latents, OpenCLIP-H text encoder). The
weights are random, so only the times mean anything; the arithmetic is the one a downloaded model runs.

Measured per configuration (seconds, each repetition separately):
  sds_step        prior.sds_loss(image) + backward to the image (VAE encode, UNet at batch 2 for CFG,
                  VAE backward), the per-iteration cost of L_SDS in Alg. 1;
  vae_encode_fb   the VAE encoder forward + backward alone;
  unet_cfg_fwd    the UNet forward at batch 2 (unconditional + conditional) alone, no gradient;
  lora_step       one finetune step at batch 2 (encode without gradient, UNet forward + backward, AdamW).

    .venv/bin/python experiments/bench_prior.py --configs tiny sd21 --reps 2
    .venv/bin/python experiments/bench_prior.py --configs tiny --reps 5 --threads 1 --out /tmp/tiny.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import apap_mi  # noqa: E402,F401
from apap_mi.prior.sd import StableDiffusionPrior  # noqa: E402
from experiments.tiny_sd import build_pipeline, sd21_base_configs, tiny_configs  # noqa: E402

CONFIGS = {"tiny": tiny_configs, "sd21": sd21_base_configs}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, reps: int) -> list[float]:
    times = []
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def bench(name: str, reps: int, device: str, dtype: torch.dtype) -> dict:
    device = torch.device(device)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        pipeline = build_pipeline(CONFIGS[name](), scratch, seed=0)
    pipeline.to(device)
    if dtype != torch.float32:
        pipeline.to(dtype=dtype)
    prior = StableDiffusionPrior(pipeline, object_name="chair")
    build_s = time.perf_counter() - t0
    R = prior.image_size
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, R, R, device=device, requires_grad=True)
    renders = torch.rand(2, 3, R, R, device=device)
    masks = torch.ones(2, 1, R, R, device=device)
    _, cond = prior.text_embeddings(prior.prompt)
    z = torch.randn(2, 4, R // pipeline.vae_scale_factor, R // pipeline.vae_scale_factor, device=device)
    emb = torch.cat([cond, cond])

    def sds_step():
        image.grad = None
        prior.sds_loss(image, gen).backward()

    def vae_encode_fb():
        image.grad = None
        prior.encode(image, gen).sum().backward()

    def unet_cfg_fwd():
        with torch.no_grad():
            prior.predict_noise(z, torch.tensor([500, 500], device=device), emb)

    def lora_step():
        prior.finetune(renders, masks, steps=1, generator=gen, progress=False)

    result = {
        "config": name,
        "image_size": R,
        "latent_size": R // pipeline.vae_scale_factor,
        "unet_params_M": sum(p.numel() for p in pipeline.unet.parameters()) / 1e6,
        "vae_params_M": sum(p.numel() for p in pipeline.vae.parameters()) / 1e6,
        "text_encoder_params_M": sum(p.numel() for p in pipeline.text_encoder.parameters()) / 1e6,
        "build_s": build_s,
    }
    for key, fn in (("sds_step", sds_step), ("vae_encode_fb", vae_encode_fb), ("unet_cfg_fwd", unet_cfg_fwd),
                    ("lora_step", lora_step)):
        result[key + "_s"] = timed(fn, device, reps)
        print(f"  {name}: {key} {', '.join(f'{t:.3f}' for t in result[key + '_s'])} s", flush=True)
    result["lora_params_M"] = sum(p.numel() for p in pipeline.unet.parameters() if p.requires_grad) / 1e6
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=["tiny", "sd21"])
    ap.add_argument("--reps", type=int, default=2, help="repetitions of each measurement (the first includes warm-up)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", choices=("float32", "float16"), default="float32")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "bench_prior.json")
    args = ap.parse_args()

    dtype = getattr(torch, args.dtype)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    env = {
        "device": args.device,
        "dtype": args.dtype,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_at_start": os.getloadavg(),
        "platform": platform.platform(),
        "weights": "random (layer sizes only)",
    }
    if args.device.startswith("cuda"):
        env["gpu"] = torch.cuda.get_device_name(torch.device(args.device))
    rows = []
    for name in args.configs:
        print(f"[bench_prior] {name} on {args.device} ({args.dtype})", flush=True)
        rows.append(bench(name, args.reps, args.device, dtype))
    env["peak_rss_GiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20

    print("\n| config | image | UNet M params | SDS step (s) | VAE enc f+b (s) | UNet CFG fwd (s) | LoRA step (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        def fmt(key):
            return " / ".join(f"{t:.3g}" for t in r[key + "_s"])

        print(f"| {r['config']} | {r['image_size']}² | {r['unet_params_M']:.1f} | {fmt('sds_step')} | "
              f"{fmt('vae_encode_fb')} | {fmt('unet_cfg_fwd')} | {fmt('lora_step')} |")
    print("(each cell: the repetitions in order; the first includes warm-up)")
    # one entry per configuration, so runs with different settings (threads) can share the file
    runs = json.loads(args.out.read_text())["runs"] if args.out.is_file() else {}
    runs.update({r["config"]: {"environment": env, "result": r} for r in rows})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"runs": runs}, indent=2))
    print(f"[bench_prior] wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
