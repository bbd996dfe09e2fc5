"""Build the exemplar prior (:mod:`apap_mi.prior.exemplar`) from renders of the prior's training seeds.

    python experiments/exemplar_prior.py render --seeds 0 300 --out experiments/runs/exemplar/renders2d_0_300.npz
    python experiments/exemplar_prior.py render --seeds 0 300 --kind 3d --out experiments/runs/exemplar/renders3d_0_300.npz
    python experiments/exemplar_prior.py build --renders experiments/runs/exemplar/renders*.npz --kinds 2d 3d \
        --out experiments/runs/exemplar/set --image-size 32 --neighbours 16

``render`` renders the 2D side view (or the 3D rig's four views) of every family sample of ``--seeds`` (training seeds only,
:data:`apap_mi.synth.benchmark.TRAIN_SEEDS`, as the embedded DDPM's data) with the DDPM's data renderer
(:func:`apap_mi.prior.train_tiny.synth_renderer`) and saves a RenderSet; ``build`` joins RenderSets into an
exemplar set with its settings, keeping the renders of ``--kinds`` (each exemplar remembers its rig; the prior
scores a render against the exemplars of the rig it came from). The shipped set's command is in
``apap_mi/data/exemplar_prior/README.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render training seeds into a RenderSet .npz")
    r.add_argument("--seeds", type=int, nargs=2, metavar=("FIRST", "STOP"), required=True)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--size", type=int, default=48, help="stored size (default 48)")
    r.add_argument("--render-resolution", type=int, default=96, help="render size before the resize (default 96)")
    r.add_argument("--kind", choices=("2d", "3d"), default="2d", help="2d: the side view of the planar mesh; "
                   "3d: the four views of the 3D rig (default 2d)")
    b = sub.add_parser("build", help="join RenderSets into an exemplar set")
    b.add_argument("--renders", type=Path, nargs="+", required=True)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--image-size", type=int, default=32)
    b.add_argument("--bandwidth", type=float, default=0.0)
    b.add_argument("--neighbours", type=int, default=0, help="k of the local Gaussian (0: the exemplars themselves; "
                   "the shipped set: 16)")
    b.add_argument("--kinds", nargs="+", default=["2d"], choices=("2d", "3d"),
                   help="rigs whose renders to keep (default 2d; the shipped set: 2d 3d)")
    args = p.parse_args(argv)
    if args.command == "render":
        from apap_mi.synth.benchmark import TRAIN_SEEDS

        first, stop = args.seeds
        if not (TRAIN_SEEDS.start <= first < stop <= TRAIN_SEEDS.stop):
            p.error(f"--seeds must lie in the training seeds {TRAIN_SEEDS.start}..{TRAIN_SEEDS.stop - 1}, "
                    f"got {first} {stop}")
    elif args.image_size < 4 or args.bandwidth < 0 or args.neighbours < 0:
        p.error("--image-size must be at least 4, --bandwidth and --neighbours at least 0")
    return args


def render(args) -> None:
    import apap_mi.synth as synth
    from apap_mi.prior.train_tiny import generate_renders, synth_renderer

    t0 = time.perf_counter()
    renderer = synth_renderer(args.render_resolution, 8, kinds=(args.kind,), exact=False)
    data = generate_renders(synth.CATEGORIES, range(*args.seeds), renderer, args.size)
    data.save(args.out)
    print(f"{len(data)} renders in {time.perf_counter() - t0:.0f} s -> {args.out}")


def build(args) -> None:
    from apap_mi.prior.exemplar import ExemplarConfig, save_exemplars
    from apap_mi.prior.train_tiny import RenderSet

    sets = [RenderSet.load(f) for f in args.renders]
    categories = sets[0].categories
    if any(s.categories != categories for s in sets):
        raise SystemExit("the RenderSets have different category lists; render them with the same families")
    keep = [np.isin(s.kinds, args.kinds) for s in sets]
    images = np.concatenate([s.images[k] for s, k in zip(sets, keep)])
    masks = np.concatenate([s.masks[k] for s, k in zip(sets, keep)])
    labels = np.concatenate([s.labels[k] for s, k in zip(sets, keep)])
    kinds = np.concatenate([s.kinds[k] for s, k in zip(sets, keep)])
    config = ExemplarConfig(image_size=args.image_size, bandwidth=args.bandwidth, neighbours=args.neighbours)
    out = save_exemplars(args.out, images, masks, labels, categories, config, kinds=kinds)
    counts = ", ".join(f"{c} {int((labels == i).sum())}" for i, c in enumerate(categories))
    per_kind = ", ".join(f"{int((kinds == k).sum())} {k}" for k in np.unique(kinds))
    print(f"{len(images)} exemplars ({per_kind}; {counts}) -> {out}")


def main(argv=None) -> int:
    args = parse(argv)
    {"render": render, "build": build}[args.command](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
