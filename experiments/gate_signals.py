"""Which signal tells, before the SecondStage, whether SDS will improve the L_h result? (validation edits)

The gate of the embedded preset (``--min-prior-gap``) reads the relative gap of the prior's denoising
error between the L_h result and the source. This script scores that gap and one more candidate on
finished runs of a batch, beside what the SecondStage then did (an SDS method against L_h only):

- ``gap``: err(V_h) / err(V_0) - 1, with the gate's own ``apap_mi.deform.gate_error``;
- ``pull``: ||mean_k dL_SDS/dV (V_h)|| / ||mean_k dL_SDS/dV (V_0)||, the norm of the SDS gradient on the
  vertices averaged over K draws (view, background, t, eps), the same draws for both shapes. The noise
  of single draws averages out; what is left is the prior's systematic pull. A source in the family
  should feel little of it, an L_h result that needs correcting more.

With the intended shape known (APAP-Synth) it also gives the cosine between the averaged descent
direction on V_h and the way from each vertex of V_h to its nearest point of the answer, and the
Chamfer and family distances of V_h + alpha (V_s - V_h) for alpha in ``ALPHAS`` (V_s: the SDS
method's result; V* is affine in J, so this is the result of keeping that fraction of the SecondStage's
change of J): does the prior's correction point the right way at all, or only go too far? Diagnoses of
the prior, not candidate gates (no answer is known at run time).

    python experiments/gate_signals.py --runs experiments/runs/tiny-M300-Ndef-Ldef-Rdef-spp4-s0-08ee92b5 \\
        --tasks 2d_table_30000_taller 2d_chair_30000_back_higher ... --sds-method ours_uadam_1e-3

Writes ``gate_signals.{md,json}`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments import common  # noqa: E402


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, help="a batch's settings-tag folder (finished runs)")
    p.add_argument("--tasks", nargs="+", help="task ids in it (validation edits)")
    p.add_argument("--sds-method", default="ours_uadam_1e-3", help="the SDS method whose effect is explained")
    p.add_argument("--baseline", default="lh_only")
    p.add_argument("--draws", type=int, default=32, help="K: (view, background, t, eps) draws averaged")
    p.add_argument("--model", default=None, help="embedded prior weights folder (default: shipped)")
    p.add_argument("--out", type=Path, default=common.RESULTS)
    p.add_argument("--name", default="gate_signals")
    common.add_from_json_argument(p)
    return p.parse_args(argv)


def mean_pull(V: np.ndarray, renderer, prior, draws: int, seed: int = 0) -> np.ndarray:
    """mean over ``draws`` of dL_SDS/dV at V (N, 3): the same (view, background, t, eps) for any V."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    Vt = torch.as_tensor(V, dtype=torch.float32).requires_grad_(True)
    total = torch.zeros_like(Vt)
    for _ in range(draws):
        view = int(torch.randint(renderer.num_views, (1,), generator=gen))
        background = torch.rand(3, generator=gen)
        rgb, _ = renderer(Vt, view=view, seed=0, background=background, need_mask=False)
        loss = prior.sds_loss(rgb.permute(2, 0, 1)[None], generator=gen)
        (g,) = torch.autograd.grad(loss, Vt)
        total += g
    return (total / draws).numpy()


ALPHAS = (0.25, 0.5, 0.75)
"""Fractions of the SecondStage's change at which the partial results are measured."""


def gate_setup(folder: Path, baseline: str, model: str | None, prior_name: str = "tiny"):
    """The edit of a run folder, the baseline's result V_h, and the embedded prior ``prior_name`` ('tiny' or
    'exemplar'; ``model``: its folder, None: shipped) with the default's renderer for that edit."""
    from apap_mi.config import DeformConfig
    from apap_mi.deform import build_renderers, configured_prior

    if not (folder / "case.json").is_file():
        raise SystemExit(f"error: no run folder {folder} (its case.json): the batch's runs are not on this machine; "
                         "run its synth_plausibility.py command first")
    inst = common.load_instance(folder)
    Vh = common.load_result(folder.parent, folder.name, baseline)
    if Vh is None:
        raise SystemExit(f"error: {folder / baseline} has no result.npz: finish that batch first")
    config = DeformConfig(prior=prior_name, model=model, object_name=inst.object_name).resolved(inst.source, inst.edit)
    prior = configured_prior(config)
    config = config.resolved(inst.source, inst.edit, prior)
    renderer, _ = build_renderers(inst.source, config, pictures_needed=False)
    return inst, Vh, prior, renderer, config.device


def gap(V0: np.ndarray, Vh: np.ndarray, renderer, prior, device) -> float:
    """The gate's gap err(V_h) / err(V_0) - 1 (:func:`apap_mi.trust.prior_gate`), with its own
    :func:`apap_mi.deform.gate_error` (the same noise for both shapes)."""
    from apap_mi.deform import gate_error
    from apap_mi.trust import prior_gate

    e0, eh = (gate_error(V, renderer, prior, device) for V in (V0, Vh))
    return prior_gate(e0, eh, 0.0).gap


def edit_gap(folder: Path, baseline: str, model: str | None, prior_name: str = "tiny") -> float:
    """:func:`gap` for the edit of a run folder, V_h being the baseline's result there."""
    inst, Vh, prior, renderer, device = gate_setup(folder, baseline, model, prior_name)
    return gap(inst.source.V, Vh, renderer, prior, device)


def task_signals(folder: Path, sds_method: str, baseline: str, draws: int, model: str | None) -> dict:
    inst, Vh, prior, renderer, device = gate_setup(folder, baseline, model)
    V0 = inst.source.V
    g0, gh = mean_pull(V0, renderer, prior, draws), mean_pull(Vh, renderer, prior, draws)
    row = {"task": folder.name, "category": inst.category, "gap": gap(V0, Vh, renderer, prior, device),
           "pull": float(np.linalg.norm(gh) / np.linalg.norm(g0))}
    if inst.target is not None:
        from scipy.spatial import cKDTree

        way = (inst.target.V[cKDTree(inst.target.V).query(Vh)[1]] - Vh).ravel()  # to the nearest answer point
        row["cos_to_answer"] = float(-gh.ravel() @ way / (np.linalg.norm(gh) * np.linalg.norm(way) + 1e-30))
    m = {k: json.loads((folder / k / "metrics.json").read_text()) for k in (sds_method, baseline)}
    for metric in ("chamfer_to_intended", "family_distance"):
        row[f"{metric}_change"] = m[sds_method][metric] - m[baseline][metric]
    Vs = common.load_result(folder.parent, folder.name, sds_method)
    if inst.target is not None and Vs is not None:
        fit = common.RunSettings().family_fit()
        partial = [common.evaluate(inst, Vh + a * (Vs - Vh), fit) for a in ALPHAS]
        for metric in ("chamfer_to_intended", "family_distance"):
            row[f"{metric}_by_alpha"] = {"0": m[baseline][metric], **{str(a): p[metric] for a, p in zip(ALPHAS, partial)},
                                         "1": m[sds_method][metric]}
    return row


def run(args) -> tuple[dict, Path, None]:
    for flag in ("runs", "tasks"):
        if not getattr(args, flag):
            raise SystemExit(f"error: --{flag} is needed (or --from-json)")
    rows = []
    for task in args.tasks:
        row = task_signals(args.runs / task, args.sds_method, args.baseline, args.draws, args.model)
        rows.append(row)
        print(json.dumps(row), flush=True)
    data = {"settings": {"runs": str(args.runs), "sds_method": args.sds_method, "baseline": args.baseline,
                         "draws": args.draws, "model": args.model}, "machine": common.machine(), "rows": rows}
    return data, args.out / args.name, None


def table(data: dict) -> str:
    s, rows = data["settings"], data["rows"]
    head = ("| edit | gap (err) | pull ratio | cos(descent, way to V*) | Chamfer change | family change |\n"
            "|---|---|---|---|---|---|")
    lines = [f"| {r['task']} | {r['gap']:+.1%} | {r['pull']:.2f} | {r.get('cos_to_answer', float('nan')):+.3f} | "
             f"{r['chamfer_to_intended_change']:+.4f} | {r['family_distance_change']:+.4f} |" for r in rows]
    text = (f"# Gate signals: {s['sds_method']} against {s['baseline']}\n\n"
            f"Runs: `{s['runs']}`; K = {s['draws']} draws; a change is {s['sds_method']} minus {s['baseline']} "
            "(negative: the SecondStage helped).\n\n" + head + "\n" + "\n".join(lines) + "\n")
    partial = [r for r in rows if "chamfer_to_intended_by_alpha" in r]
    if partial:
        alphas = list(partial[0]["chamfer_to_intended_by_alpha"])
        text += ("\n## Keeping a fraction alpha of the SecondStage's change (V_h + alpha (V_s - V_h))\n\n"
                 "Chamfer to intended / distance to the family; alpha 0 is the baseline's result, 1 the SDS method's.\n\n"
                 "| edit | " + " | ".join(f"alpha {a}" for a in alphas) + " |\n|---|" + "---|" * len(alphas) + "\n")
        text += "\n".join(f"| {r['task']} | " + " | ".join(
            f"{r['chamfer_to_intended_by_alpha'][a]:.4f} / {r['family_distance_by_alpha'][a]:.4f}" for a in alphas) + " |"
            for r in partial) + "\n"
    return text


def main(argv=None) -> int:
    return common.write_md_json(parse(argv), run, table)


if __name__ == "__main__":
    sys.exit(main())
