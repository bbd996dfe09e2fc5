"""How closely does the instance LoRA fit the source, by the layers it adapts and its steps? (validation edits)

The embedded prior's only attention blocks work at 6 x 6 pixels, so a LoRA on the attention
projections (the paper's) can change little of what the network knows about thin parts. For each
finished edit of a batch this script trains the instance LoRA the way ``deform`` does (the source's
renders from the rig's views, ``DeformConfig.lora_*``, seeded) with each (scope, steps) of
``--variants``, and scores with the adapter on:

- ``source``: the denoising error of the source's renders, relative to the prior without an adapter
  (how much of the instance the adapter learnt);
- ``gap``: err(V_h) / err(V_0) - 1 with the adapter, V_h the L_h result (how much less likely the
  adapted prior finds the L_h result than the source: what the SecondStage can correct).

Errors are ``apap_mi.deform.gate_error(..., adapted=True)``: the gate's denoising error with the
adapter on, the same t grid, noises and backgrounds for every shape and variant (common random numbers).

    python experiments/lora_fit.py --runs experiments/runs/tiny-M300-Ndef-Ldef-Rdef-spp4-s0-08ee92b5 \\
        --tasks 2d_table_30000_taller 2d_stool_30000_taller ...

Writes ``lora_fit.{md,json}`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402

VARIANTS = ("none:0", "attention:60", "attention:300", "attention+resnets:60", "attention+resnets:300")
"""(scope, LoRA steps) pairs; 'none:0' is the prior without an adapter."""


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, help="a batch's settings-tag folder (finished L_h only runs)")
    p.add_argument("--tasks", nargs="+", help="task ids in it (validation edits)")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), help="SCOPE:STEPS pairs (none:0: no adapter)")
    p.add_argument("--baseline", default="lh_only")
    p.add_argument("--model", default=None, help="embedded prior weights folder (default: shipped)")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    p.add_argument("--name", default="lora_fit")
    common.add_from_json_argument(p)
    return p.parse_args(argv)


def task_rows(folder: Path, variants: list[str], baseline: str, model: str | None) -> list[dict]:
    from apap_mi.config import DeformConfig
    from apap_mi.deform import build_renderers, configured_prior, gate_error, train_instance_adapter
    from apap_mi.prior.tiny import TinyPrior

    inst = common.load_instance(folder)
    V0, Vh = inst.source.V, common.load_result(folder.parent, folder.name, baseline)
    rows, plain, renderer = [], None, None
    for variant in variants:
        scope, steps = variant.split(":")
        config = DeformConfig(prior="tiny", model=model, object_name=inst.object_name, lora_steps=int(steps),
                              lora_scope=None if scope == "none" else scope).resolved(inst.source, inst.edit)
        prior = configured_prior(config, TinyPrior(model, object_name=inst.object_name))  # a fresh adapter
        config = config.resolved(inst.source, inst.edit, prior)
        if renderer is None:  # the scope and steps do not change what the prior sees
            renderer, _ = build_renderers(inst.source, config, pictures_needed=False)
        seconds = 0.0
        if scope != "none":
            _, seconds = train_instance_adapter(prior, renderer, V0, config, progress=False)
        e0, eh = (gate_error(V, renderer, prior, config.device, adapted=True) for V in (V0, Vh))
        plain = e0 if scope == "none" else plain
        rows.append({"task": folder.name, "category": inst.category, "scope": scope, "steps": int(steps),
                     "seconds": seconds, "error_source": e0, "error_lh": eh, "gap": eh / e0 - 1,
                     "source_vs_plain": None if plain is None else e0 / plain - 1})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def run(args) -> tuple[dict, Path, None]:
    for flag in ("runs", "tasks"):
        if not getattr(args, flag):
            raise SystemExit(f"error: --{flag} is needed (or --from-json)")
    if args.variants[0] != "none:0":
        raise SystemExit("error: the first of --variants must be none:0 (the reference without an adapter)")
    rows = [r for task in args.tasks for r in task_rows(args.runs / task, args.variants, args.baseline, args.model)]
    data = {"settings": {"runs": str(args.runs), "baseline": args.baseline, "variants": args.variants,
                         "model": args.model}, "machine": common.machine(), "rows": rows}
    return data, args.out / args.name, None


def table(data: dict) -> str:
    s, rows = data["settings"], data["rows"]
    variants = s["variants"]
    head = ("| edit | " + " | ".join(v.replace(":", ", ") + " steps" for v in variants) + " |\n|---|"
            + "---|" * len(variants))
    by_task: dict[str, dict] = {}
    for r in rows:
        by_task.setdefault(r["task"], {})[f"{r['scope']}:{r['steps']}"] = r

    def cell(r):
        own = "" if r["source_vs_plain"] is None or r["scope"] == "none" else f"source {r['source_vs_plain']:+.1%}, "
        return f"{own}gap {r['gap']:+.1%}"

    lines = [f"| {t} | " + " | ".join(cell(v[k]) for k in variants) + " |" for t, v in by_task.items()]
    means = []
    for k in variants:
        sel = [v[k] for v in by_task.values()]
        src = [r["source_vs_plain"] for r in sel if r["scope"] != "none"]
        means.append((f"source {sum(src) / len(src):+.1%}, " if src else "")
                     + f"gap {sum(r['gap'] for r in sel) / len(sel):+.1%}")
    seconds = [sum(v[k]["seconds"] for v in by_task.values()) / len(by_task) for k in variants]
    return (f"# Instance LoRA: how closely it fits the source\n\nRuns: `{s['runs']}` (baseline {s['baseline']}); "
            "denoising errors with the adapter on, the same t, noises and backgrounds throughout. 'source': the "
            "source's error relative to the prior without an adapter; 'gap': err(L_h result) / err(source) - 1 "
            "under the same adapter.\n\n" + head + "\n" + "\n".join(lines) + "\n| **mean** | " + " | ".join(means)
            + " |\n| LoRA seconds (mean) | " + " | ".join(f"{x:.1f}" for x in seconds) + " |\n")


def main(argv=None) -> int:
    return common.write_md_json(parse(argv), run, table)


if __name__ == "__main__":
    sys.exit(main())
