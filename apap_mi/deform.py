"""As-Plausible-As-Possible deformation: Alg. 1 of the paper.

    J <- J_0
    FirstStage:  M iterations   J <- Adam(J, grad_J  w_h L_h(V*(J)))
    SecondStage: N iterations   J <- Adam(J, grad_J (w_h L_h(V*(J)) + w_sds L_SDS(R(V*(J), C_i))
                                                     + w_c L_c(V*(J)) + w_sym L_sym(V*(J))))

with V*(J) the anchored Poisson solve of Eqn. 4 (:class:`apap_mi.geometry.PoissonSystem`), R the
Mitsuba renderer (:class:`apap_mi.render.Renderer`) and L_SDS from an image prior
(:mod:`apap_mi.prior`), instance-adapted with LoRA on renders of the source beforehand. L_c, the
ground contact (:mod:`apap_mi.geometry.contact`; w_c = ``config.w_contact``), keeps the feet of an object
anchored on the ground on it; L_sym (:mod:`apap_mi.geometry.symmetry`; w_sym = ``config.w_symmetry``) keeps
the source's mirror planes. Both are 0 in the paper.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import gc
import json
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from apap_mi.config import DeformConfig, prepare_edit  # noqa: F401  (this module's API: deform(mesh, edit, DeformConfig(...)))
from apap_mi.edit import Edit
from apap_mi.errors import UserError
from apap_mi.geometry.contact import UP_AXIS, ground_contact
from apap_mi.geometry.mesh import Mesh, drop_small_components
from apap_mi.geometry.operators import flatten_jacobians, jacobians
from apap_mi.geometry.poisson import PoissonSystem, RestrictedSolve
from apap_mi.geometry.symmetry import mirror_planes
from apap_mi.metrics import handle_error
from apap_mi.options import TURNING_INITS
from apap_mi.optim import make_optimizer
from apap_mi.presets import SKIP_EVIDENCE, preset
from apap_mi.trust import GateResult, Safeguards, TrustResult, prior_gate, trust_region



class StopRequested(KeyboardInterrupt):
    """Raised when ``deform``'s ``on_iteration`` callback asks to stop: handled like Ctrl-C (the state at
    the last iteration boundary is saved, so the run can be resumed)."""


class DeformError(UserError, RuntimeError):
    """The optimisation cannot go on (non-finite values, bad configuration); the message says why."""


@dataclass
class Result:
    """Outcome of :func:`deform`."""

    mesh: Mesh
    """The deformed mesh (normalised units; ``save_obj`` writes it in the input's units)."""
    J: torch.Tensor
    """Final Jacobian field (F, 3, 3)."""
    edit: Edit
    """The edit as used (with region handles/anchors)."""
    config: DeformConfig
    """The resolved configuration."""
    history: dict[str, list[float]]
    """Per-iteration 'stage', 'L_h', 'L_sds'."""
    seconds: dict[str, dict[str, float]]
    """Per stage: 'total' and a breakdown ('solve', 'render', 'prior', 'backward', 'step')."""
    handle_error_before: float
    handle_error_after: float
    contact_vertices: int = 0
    """Vertices the SecondStage's ground contact kept on the ground (0: none; ``apap_mi.geometry.contact``)."""
    mirror_planes: tuple[str, ...] = ()
    """Normals ('x', 'z') of the source's mirror planes the SecondStage kept (``apap_mi.geometry.symmetry``)."""
    safeguards: Safeguards = field(default_factory=Safeguards)
    """What the SecondStage's safeguards decided (``apap_mi.trust``): why it was skipped for an unknown
    object, the gate's errors, the trust region's alpha and IoUs."""


# ----------------------------------------------------------------------------------------------
# Losses and solves


def handle_loss(V: torch.Tensor, handle_ids: torch.Tensor | None, T_h: torch.Tensor) -> torch.Tensor:
    """L_h = mean over handle vertices of ||K_h V - T_h||^2 (Eqn. 5, official normalisation).

    ``handle_ids`` None: ``V`` holds the handles' rows only (K_h V, in T_h's order)."""
    V_h = V if handle_ids is None else V[handle_ids]
    return ((V_h - T_h) ** 2).sum(dim=-1).mean()


def contact_loss(V: torch.Tensor, contact_ids: torch.Tensor, heights: torch.Tensor) -> torch.Tensor:
    """L_c = mean over the ground-contact vertices of (y(V) - y(V_source))^2 (:mod:`apap_mi.geometry.contact`)."""
    return ((V[contact_ids, UP_AXIS] - heights) ** 2).mean()


def symmetry_loss(V: torch.Tensor, V_source: torch.Tensor, planes) -> torch.Tensor:
    """L_sym = sum over the source's mirror planes (axis, pi) of mean over v of ||D_v - S D_pi(v) - 2 delta n||^2, with
    D = V - V_source, S the reflection's linear part and delta the plane's shift, at its minimiser
    (:mod:`apap_mi.geometry.symmetry`)."""
    D = V - V_source
    total = torch.zeros((), dtype=V.dtype, device=V.device)
    for axis, mirror in planes:
        sign = torch.ones(3, dtype=V.dtype, device=V.device)
        sign[axis] = -1.0
        r = D - D[mirror] * sign
        along = r[:, axis] - r[:, axis].mean()  # the plane may shift along its normal
        total = total + (along ** 2 + (r ** 2).sum(dim=1) - r[:, axis] ** 2).mean()
    return total


def poisson_init(mesh: Mesh, edit: Edit, G=None, M=None, J=None) -> np.ndarray:
    """J of the Poisson solve with the handles as hard constraints (Table 1, 'Poisson init.').

    argmin_V ||L V - G^T M J_0||^2 subject to V = T at the handles and the anchors, by eliminating
    the constrained rows; returns the Jacobians (F, 3, 3) of that V, which the anchored system of
    Eqn. 4 reproduces exactly (so the handles are met at the start of the SecondStage). ``J``
    (F, 3, 3) replaces J_0 = G V_0 (the turned field of 'transforms_poisson').
    """
    from scipy.sparse.linalg import splu

    from apap_mi.geometry.operators import grad, laplacian, mass

    G = grad(mesh.V, mesh.F) if G is None else G
    M = mass(mesh.V, mesh.F) if M is None else M
    L = laplacian(G, M)
    b = np.concatenate([edit.anchor_ids, edit.handle_ids])
    T = np.concatenate([edit.anchor_targets, edit.handle_targets])
    free = np.setdiff1d(np.arange(len(mesh.V)), b)
    r = G.T @ (M @ (G @ mesh.V if J is None else flatten_jacobians(np.asarray(J))))  # G^T M J_0, J_0 = G V_0
    L_f, L_b = L[:, free], L[:, b]
    V = mesh.V.copy()
    V[b] = T
    V[free] = splu((L_f.T @ L_f).tocsc()).solve(L_f.T @ (r - L_b @ T))
    if mesh.is_planar:
        V[:, 2] = 0.0
    return jacobians(G, V)


def arap_init(mesh: Mesh, edit: Edit, G) -> np.ndarray:
    """J of the ARAP deformation (Table 1, 'ARAP init.')."""
    from apap_mi.baselines import arap

    return jacobians(G, arap(mesh, edit).V)


def _iteration_generator(seed: int, stage: int, iteration: int) -> torch.Generator:
    """A generator that depends only on (seed, stage, iteration), so a resumed run draws the same."""
    return torch.Generator().manual_seed((seed * 1_000_003 + stage * 100_003 + iteration) % (2**63))


# ----------------------------------------------------------------------------------------------
# Checkpoints


@dataclass
class _State:
    J: torch.Tensor
    stage: int  # 1 or 2: the stage the next iteration belongs to
    iteration: int  # next iteration to run within that stage
    optimizer: dict | None
    history: dict[str, list[float]] = field(default_factory=lambda: {"stage": [], "L_h": [], "L_sds": []})
    seconds: dict[str, dict[str, float]] = field(default_factory=dict)
    J_first: torch.Tensor | None = None  # J where the SecondStage started (the L_h result): the trust region's centre


def save_state(path: Path, state: _State, config: DeformConfig) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "J": state.J.detach().cpu(),
            "stage": state.stage,
            "iteration": state.iteration,
            "optimizer": state.optimizer,
            "history": state.history,
            "seconds": state.seconds,
            "J_first": state.J_first.detach().cpu() if state.J_first is not None else None,
            "config": dataclasses.asdict(config),
        },
        tmp,
    )
    tmp.replace(path)


def load_state(path: Path, config: DeformConfig, device) -> _State:
    data = torch.load(path, map_location="cpu", weights_only=False)
    saved = data["config"]
    ignore = {"checkpoint_every", "frame_every", "device", "variant"}
    diff = {k: (saved.get(k), v) for k, v in dataclasses.asdict(config).items() if k not in ignore and saved.get(k) != v}
    if diff:
        raise DeformError(
            f"{path} was written with different settings and cannot be resumed with these: "
            + ", ".join(f"{k} (saved {a!r}, now {b!r})" for k, (a, b) in diff.items())
        )
    return _State(
        J=data["J"].to(device),
        stage=data["stage"],
        iteration=data["iteration"],
        optimizer=data["optimizer"],
        history=data["history"],
        seconds=data["seconds"],
        J_first=data["J_first"].to(device) if data.get("J_first") is not None else None,
    )


# ----------------------------------------------------------------------------------------------
# The optimisation


class _Timer:
    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    def __call__(self, key: str):
        timer = self

        class _Ctx:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                timer.seconds[key] += time.perf_counter() - self.t

        return _Ctx()


def _check_finite(it: int, stage: int, values: dict[str, torch.Tensor], J: torch.Tensor, checkpoint: Path | None):
    bad = [k for k, v in values.items() if not torch.isfinite(v).all()]
    if J.grad is not None and not torch.isfinite(J.grad).all():
        bad.append("grad J")
    if bad:
        where = f"the last good checkpoint is {checkpoint}" if checkpoint is not None and checkpoint.exists() else "no checkpoint was written yet"
        raise DeformError(
            f"stage {stage}, iteration {it}: {', '.join(bad)} became NaN/Inf "
            f"({', '.join(f'{k}={float(v.detach().float().mean()):.4g}' for k, v in values.items())}); "
            f"stopped, {where}. Try a lower lr or w_sds, or check the edit's targets."
        )


@dataclass
class Problem:
    """What Alg. 1 optimises: the mesh, the edit as used, its Poisson system and the targets as tensors."""

    mesh: Mesh
    """The source (after ``drop_floating``), normalised units."""
    edit: Edit
    """The edit as given (on ``mesh``'s vertices): the handle error is measured on it."""
    edit_used: Edit
    """The edit as the optimiser uses it (region handles/anchors grown per the config)."""
    system: PoissonSystem
    """Eqn. 4 prefactorised for ``edit_used``'s anchors."""
    handle_ids: torch.Tensor
    """K_h as indices (H,)."""
    T_h: torch.Tensor
    """(H, 3) handle targets."""
    T_a: torch.Tensor
    """(A, 3) anchor targets, in the order of ``system.anchor_ids``."""
    handle_solve: RestrictedSolve | None = None
    """K_h V* without a full solve (:meth:`PoissonSystem.restricted`), for the FirstStage, whose loss
    reads nothing else; None where it would not fit in memory (then the full solve)."""
    contact_ids: torch.Tensor | None = None
    """The SecondStage's ground contact (:func:`apap_mi.geometry.contact.ground_contact`: ``config.w_contact`` > 0
    and an anchor on the ground) as vertex indices, or None."""
    contact_heights: torch.Tensor | None = None
    """Their source heights."""
    mirrors: tuple[tuple[int, torch.Tensor], ...] = ()
    """The source's mirror planes the SecondStage keeps (:func:`apap_mi.geometry.symmetry.mirror_planes`:
    ``config.w_symmetry`` > 0) as (axis, pi) pairs, for :func:`symmetry_loss`; none where off or absent."""
    V_source: torch.Tensor | None = None
    """``mesh.V`` as a tensor, where ``mirrors`` needs it."""

    @property
    def structure_terms(self) -> bool:
        """The SecondStage has a ground contact or a mirror plane to keep (terms on the full V)."""
        return self.contact_ids is not None or bool(self.mirrors)


@dataclass
class _Run:
    """The fixed context of the stages of one run (what every iteration reads, nothing it changes)."""

    problem: Problem
    config: DeformConfig
    checkpoint: Path | None
    frame_hook: object | None
    progress: bool
    on_iteration: object | None = None
    smoother: object | None = None
    """(I + lambda L_F)^-1 applied to the SecondStage gradient of J (``config.smooth_length`` > 0), or None."""


def build_problem(mesh: Mesh, edit: Edit, config: DeformConfig) -> Problem:
    """Drop floating pieces if asked, grow regions, factorise Eqn. 4 (``config`` resolved)."""
    if config.drop_floating:
        mesh, old_to_new = drop_small_components(mesh, edit.anchor_ids)
        edit = remap_edit(edit, old_to_new)
    used = prepare_edit(mesh, edit, config)
    device = torch.device(config.device)
    system = PoissonSystem(mesh.V, mesh.F, used.anchor_ids, anchor_weight=config.anchor_weight,
                           planar=config.dim == "2d" and mesh.is_planar and bool(config.keep_planar), device=device)
    as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float64, device=device)  # noqa: E731
    contact = None
    if config.runs_second_stage and config.w_contact:
        contact = ground_contact(mesh.V, used.anchor_ids, used.handle_ids, config.contact_tolerance)
    symmetry = ()
    if config.runs_second_stage and config.w_symmetry:
        symmetry = tuple(mirror_planes(mesh.V, mesh.F, config.symmetry_tolerance, planar=mesh.is_planar))
    return Problem(mesh=mesh, edit=edit, edit_used=used, system=system,
                   mirrors=tuple((r.axis, torch.as_tensor(r.mirror, device=device)) for r in symmetry),
                   V_source=as_tensor(mesh.V) if symmetry else None,
                   handle_ids=torch.as_tensor(used.handle_ids, device=device),
                   T_h=as_tensor(used.handle_targets), T_a=as_tensor(used.anchor_targets),
                   handle_solve=system.restricted(used.handle_ids),
                   contact_ids=torch.as_tensor(contact.ids, device=device) if contact is not None else None,
                   contact_heights=as_tensor(contact.heights) if contact is not None else None)


def _run_stage(run: _Run, stage: int, iterations: int, state: _State, sds_term) -> None:
    """Run (the rest of) one stage of Alg. 1, updating ``state`` in place; checkpoints on the way."""
    from apap_mi.progress import progress_bar

    config = run.config
    J = state.J.detach().clone().requires_grad_(True)
    lr = config.lr_second if stage == 2 and config.lr_second is not None else config.lr
    opt = make_optimizer(config.optimizer_second if stage == 2 else "adam", [J], lr)
    if state.optimizer is not None and state.stage == stage and state.iteration > 0:
        opt.load_state_dict(state.optimizer)
    start = state.iteration if state.stage == stage else 0
    timer, t0 = _resumed_timer(state, stage)
    bar = progress_bar(range(start, iterations), desc=f"stage {stage}", disable=not run.progress, initial=start,
                       total=iterations, leave=True)
    done = start  # iterations completed (stepped and recorded)

    def snapshot(next_it: int) -> None:
        state.J = J.detach().clone()
        state.stage, state.iteration = stage, next_it
        state.optimizer = opt.state_dict()
        state.seconds[f"stage{stage}"] = {**timer.seconds, "total": time.perf_counter() - t0}
        if run.checkpoint is not None:
            save_state(run.checkpoint, state, config)

    try:
        for it in bar:
            frame = run.frame_hook is not None and config.frame_every and (it + 1) % config.frame_every == 0
            V, l_h, l_sds = _iteration(run, stage, it, J, opt, sds_term, timer,
                                       need_V=bool(frame) or run.on_iteration is not None)
            done = it + 1
            state.history["stage"].append(stage)
            state.history["L_h"].append(l_h)
            state.history["L_sds"].append(l_sds)
            bar.set_postfix(L_h=f"{l_h:.2e}", SDS=f"{l_sds:.2e}", refresh=False)
            if frame:
                run.frame_hook(stage, done, V.detach())
            if run.checkpoint is not None and config.checkpoint_every and done % config.checkpoint_every == 0:
                snapshot(done)
            if run.on_iteration is not None and run.on_iteration(stage, done, V.detach()):
                raise StopRequested(f"stopped by the caller at stage {stage}, iteration {done}")
    except KeyboardInterrupt:
        snapshot(done)  # a resumable state at the last iteration boundary
        bar.close()
        raise
    bar.close()
    snapshot(iterations)


def _resumed_timer(state: _State, stage: int) -> tuple["_Timer", float]:
    """A timer that continues the stage's saved times, and the start time that continues its total."""
    saved = state.seconds.get(f"stage{stage}", {})
    timer = _Timer()
    timer.seconds.update({k: v for k, v in saved.items() if k != "total"})
    return timer, time.perf_counter() - saved.get("total", 0.0)


def _iteration(run: _Run, stage: int, it: int, J: torch.Tensor, opt, sds_term, timer,
               need_V: bool = True) -> tuple[torch.Tensor | None, float, float]:
    """One Adam step of w_h L_h + w_sds L_SDS (+ w_c L_c + w_sym L_sym in the SecondStage) on J; returns (V before
    the step, L_h, L_SDS).

    With L_h alone only K_h V is solved for (``problem.handle_solve``); V is then solved (no graph)
    only where ``need_V`` asks for it, else returned as None."""
    p, config = run.problem, run.config
    gen = _iteration_generator(config.seed, stage, it)
    structure = stage == 2 and p.structure_terms
    with timer("solve"):
        if sds_term is None and not structure and p.handle_solve is not None:
            V = None
            L_h = handle_loss(p.handle_solve.solve(J, p.T_a), None, p.T_h)
        else:
            V = p.system.solve(J, p.T_a)
            L_h = handle_loss(V, p.handle_ids, p.T_h)
    L_sds = sds_term(V, it, gen, timer) if sds_term is not None else torch.zeros((), dtype=L_h.dtype)
    loss = config.w_h * L_h + config.w_sds * L_sds
    if structure and p.contact_ids is not None:
        loss = loss + config.w_contact * contact_loss(V, p.contact_ids, p.contact_heights)
    if structure and p.mirrors:
        loss = loss + config.w_symmetry * symmetry_loss(V, p.V_source, p.mirrors)
    opt.zero_grad(set_to_none=True)
    with timer("backward"):
        loss.backward()
    _check_finite(it, stage, {"L_h": L_h, "L_sds": L_sds}, J, run.checkpoint)
    if V is None and need_V:
        with timer("solve"), torch.no_grad():
            V = p.system.solve(J, p.T_a)
    with timer("step"):
        if stage == 2 and run.smoother is not None:
            J.grad = run.smoother(J.grad)
        opt.step()
    return V, float(L_h.detach()), float(L_sds.detach())


def sds_timesteps(sds, t_max: float | None = None, t_max_end: float = 0.0):
    """The prior's SDS settings with the timestep range capped at ``t_max`` (None: the prior's own) and,
    where ``t_max_end`` is not 0, a decreasing schedule: t_max falls linearly to ``t_max_end``."""
    if t_max is not None:
        if not sds.t_min < t_max:
            raise DeformError(f"sds_t_max {t_max} must exceed the prior's t_min {sds.t_min}")
        sds = dataclasses.replace(sds, t_max=t_max)
    if t_max_end:
        if not sds.t_min < t_max_end <= sds.t_max:
            raise DeformError(f"sds_t_max_end {t_max_end} must lie in (t_min, t_max] = ({sds.t_min}, {sds.t_max}] "
                              "of the prior's SDS range: the schedule only lowers t_max")
        sds = dataclasses.replace(sds, t_max_end=t_max_end)
    return sds


def remap_edit(edit: Edit, old_to_new: np.ndarray) -> Edit:
    """The edit on a mesh whose vertices were renumbered (``old_to_new[i] = -1``: removed)."""
    h, a = old_to_new[edit.handle_ids], old_to_new[edit.anchor_ids]
    if np.any(h < 0) or np.any(a < 0):
        raise DeformError("a handle or anchor lies on a component that was dropped")
    return dataclasses.replace(edit, handle_ids=h, anchor_ids=a)


class _DrJitThreads:
    """Temporarily set Dr.Jit's worker-thread count (a process-wide setting), restoring it on exit."""

    def __init__(self, count: int | None):
        self.count = count

    def __enter__(self):
        if self.count is not None:
            import drjit as dr

            self.previous = dr.thread_count()
            dr.set_thread_count(self.count)

    def __exit__(self, *exc):
        if self.count is not None:
            import drjit as dr

            dr.set_thread_count(self.previous)


def deform(
    mesh: Mesh,
    edit: Edit,
    config: DeformConfig | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    prior=None,
    on_iteration=None,
) -> Result:
    """Deform ``mesh`` by ``edit`` with Alg. 1; writes the outputs into ``out_dir`` when given.

    ``prior`` overrides the prior named in the config (an :class:`apap_mi.prior.Prior` instance).
    ``on_iteration(stage, iteration, V)`` (V: (N, 3) torch tensor, normalised units, before that
    iteration's step) is called after every iteration, e.g. for a live preview; returning True stops
    the run as Ctrl-C does (:class:`StopRequested`; ``out_dir/state.pt`` then resumes it).
    With ``resume``, ``out_dir/state.pt`` is continued to the same result as an uninterrupted run
    (bitwise with ``config.deterministic``).
    """
    config = config or DeformConfig()
    previous = torch.get_num_threads()
    try:
        if config.torch_threads is not None:
            torch.set_num_threads(config.torch_threads)
        with _DrJitThreads(1 if config.deterministic else None):
            return _deform(mesh, edit, config, out_dir, resume, progress, prior, on_iteration)
    finally:
        torch.set_num_threads(previous)
        # Matplotlib's mathtext (log-axis tick labels in loss.png) raises and catches pyparsing exceptions
        # whose tracebacks form reference cycles through the frames of _deform, pinning the Poisson
        # system's native Cholesky factor until the next collection. Collect now, so it is freed when
        # deform returns (and nanobind does not report it as leaked at interpreter exit).
        gc.collect()


def _deform(mesh, edit, config, out_dir, resume, progress, prior, on_iteration=None) -> Result:
    """Alg. 1 as its steps: problem, prior, renderers, instance adaptation, stages, outputs."""
    from apap_mi import outputs

    adapter = given_adapter(config)  # a wrong --lora-dir fails before any model is loaded
    named = adapter.metadata.object_name if adapter is not None and adapter.metadata is not None else None
    given_object = config.object_name
    config = config.resolved(mesh, edit, prior, adapter_object_name=named)
    out = Path(out_dir) if out_dir is not None else None
    checkpoint = out / "state.pt" if out is not None else None
    if resume and (checkpoint is None or not checkpoint.exists()):
        raise DeformError(f"--resume: {checkpoint} not found; start the run without --resume")
    problem = build_problem(mesh, edit, config)
    prior = configured_prior(config, prior)
    config = config.resolved(problem.mesh, edit, prior)  # the preset's resolution may depend on the prior's size
    if config.resolution is None and config.runs_second_stage:
        raise DeformError(f"prior {prior.name!r} has no image_size: give --resolution")
    if out is not None:  # only now: a bad mesh, edit or model must not cost the previous run's files
        out.mkdir(parents=True, exist_ok=True)
        outputs.remove_previous_outputs(out, keep_state=resume)
    renderer, pictures = build_renderers(problem.mesh, config, pictures_needed=out is not None)
    lora_info = None
    if adapter is not None:
        lora_info = load_given_adapter(prior, adapter, given_object)
    config, skip_reason = skipped_second_stage(config, prior)  # after the adapter, whose metadata may name the object
    if adapter is None and config.adapts:
        lora_info = _instance_adaptation(prior, renderer, problem.mesh, config, out, progress)
    state = load_state(checkpoint, config, problem.system.device) if resume else initial_state(problem, config)
    frames = outputs.FrameRecorder(out / "frames", pictures) if out is not None and config.frame_every else None
    run = _Run(problem, config, checkpoint, frames.add if frames is not None else None, progress, on_iteration,
               smoother=build_smoother(problem, config))
    sds_term = (_make_sds_term(renderer, prior, config, problem.mesh.V) if config.runs_second_stage and config.w_sds
                else None)
    with prior_session(prior, config):
        gate = optimise(run, state, sds_term,
                        gate=None if skip_reason else make_gate(problem, config, renderer, prior))
    safeguards = Safeguards(skip_reason=skip_reason, gate=gate)
    V = None
    if not safeguards.skipped_second_stage:  # else J is the L_h result: nothing for the trust region to scale back
        trust, trust_off, V = apply_trust_region(problem, config, state, renderer, prior)
        safeguards = dataclasses.replace(safeguards, trust_region=trust, trust_region_off=trust_off)
    result = _result(problem, config, state, safeguards, V)
    if out is not None:
        sds = dataclasses.asdict(prior.sds) if config.runs_second_stage else None
        outputs.write_all(out, problem.mesh, problem.edit, result, pictures, frames,
                          prior_name=prior.name if prior is not None else config.prior, lora_info=lora_info, sds=sds)
    return result


def skipped_second_stage(config: DeformConfig, prior) -> tuple[DeformConfig, str | None]:
    """(config, None), or the config with the SecondStage off and why, with a warning: when the preset
    skips it in this dimension (``config.skip_second_stage``), or when ``config.skip_unknown`` and the
    prior has no model of the object (``prior.knows_object``). The run then gives the L_h result."""
    if not config.runs_second_stage:
        return config, None
    if config.preset_skips_second_stage and preset(config.prior, config.dim, config.preset).skip_second_stage:
        reason = (f"the {config.preset} preset of prior '{config.prior}' runs no SecondStage in {config.dim.upper()}: "
                  "on its validation edits there the SDS term took shapes farther from the intended ones than L_h "
                  f"alone ({SKIP_EVIDENCE.get(config.prior, 'experiments/README.md')}), so the result is the L_h one "
                  "(--no-skip-second-stage runs it)")
    elif config.preset_skips_second_stage:
        reason = "the SecondStage was skipped as asked (--skip-second-stage), so the result is the L_h one"
    elif config.skip_unknown and not getattr(prior, "knows_object", True):
        reason = (f"the prior has no model of '{config.object_name}', so the SecondStage was skipped and the result "
                  "is the L_h one (--object NAME names a category it knows; --no-skip-unknown runs it anyway, held "
                  "back by the trust region)")
    else:
        return config, None
    warnings.warn(reason, stacklevel=4)
    return dataclasses.replace(config, stages="first"), reason


def build_smoother(problem: Problem, config: DeformConfig):
    """The SecondStage's Large Steps preconditioner on J (None when off or when there is no SecondStage)."""
    if not config.runs_second_stage or not config.smooth_length:
        return None
    from apap_mi.geometry.smoothing import JacobianSmoother

    return JacobianSmoother(problem.mesh.V, problem.mesh.F, config.smooth_length)


def configured_prior(config: DeformConfig, prior=None):
    """The prior of the SecondStage (None without one): ``prior`` or the config's, with its SDS and
    LoRA settings.

    A ``sds_t_max``, guidance scale, draw count or LoRA background other than the prior's acts on a
    shallow copy, so the caller's prior keeps its settings (the copy shares the weights).
    """
    if not config.runs_second_stage:
        return prior
    if prior is None:
        from apap_mi.prior.factory import load_prior

        prior = load_prior(config.prior, device=config.device, model=config.model, object_name=config.object_name)
    try:
        prior = prior.for_rig(config.rig)
    except ValueError as e:
        raise DeformError(str(e)) from None
    sds = prior.sds
    if config.sds_t_max is not None or config.sds_t_max_end:
        sds = sds_timesteps(sds, config.sds_t_max, config.sds_t_max_end)
    if config.sds_guidance_scale is not None:
        sds = dataclasses.replace(sds, guidance_scale=config.sds_guidance_scale)
    if config.sds_draws is not None and config.sds_draws != sds.draws:
        if config.sds_draws > 1 and not prior.batched_draws:
            raise DeformError(f"prior {prior.name!r} draws one (t, eps) per SDS gradient; --sds-draws "
                              f"{config.sds_draws} needs the embedded prior (--prior tiny)")
        sds = dataclasses.replace(sds, draws=config.sds_draws)
    if config.sds_denoise_steps is not None and config.sds_denoise_steps != sds.denoise_steps:
        if config.sds_denoise_steps > 1 and not prior.supports_denoise_steps:
            raise DeformError(f"prior {prior.name!r} scores a render against its one-step prediction only; "
                              f"--sds-denoise-steps {config.sds_denoise_steps} needs the embedded prior (--prior tiny)")
        sds = dataclasses.replace(sds, denoise_steps=config.sds_denoise_steps)
    if sds != prior.sds:
        prior = copy.copy(prior)
        prior.sds = sds
    if config.sds_variant == "dds" and not prior.supports_reference:
        raise DeformError(f"prior {prior.name!r} cannot score a render against a reference, which --sds-variant dds "
                          "needs; use --sds-variant sds or --prior tiny (or sd)")
    if config.min_prior_gap and not prior.has_denoising_error:
        raise DeformError(f"prior {prior.name!r} cannot score how plausible a render is, which the SecondStage's gate "
                          f"(--min-prior-gap {config.min_prior_gap}) needs; use --min-prior-gap 0 or the embedded "
                          "prior (--prior tiny)")
    lora = getattr(prior, "lora", None)  # the training settings of a prior with instance adaptation
    if config.adapts and lora is not None:
        from apap_mi.prior.lora import SCOPE_TARGETS

        wanted = dataclasses.replace(lora, background=config.lora_background,
                                     target_modules=SCOPE_TARGETS[config.lora_scope])
        if wanted != lora:
            prior = copy.copy(prior)
            prior.lora = wanted
    return prior


def given_adapter(config: DeformConfig):
    """The checked ``config.lora_dir`` (:class:`apap_mi.prior.adapters.AdapterFolder`), or None when none
    is given or the run adapts no prior (``--stages first``)."""
    if config.lora_dir is None or not config.adapts:
        return None
    from apap_mi.prior.adapters import find_adapter

    return find_adapter(config.lora_dir)


def load_given_adapter(prior, adapter, object_name: str | None) -> dict:
    """Load ``adapter`` into ``prior`` instead of the instance adaptation; its report.json entry.

    ``object_name`` is the name the user gave (it wins over the adapter's metadata.json, see
    ``Prior.load_adapter``). An adapter that does not fit the prior (another architecture, a damaged
    file) is an :class:`~apap_mi.prior.adapters.AdapterError` naming the folder.
    """
    from apap_mi.prior.adapters import AdapterError

    if not prior.supports_finetune:
        raise AdapterError(f"--lora-dir {adapter.directory}: prior '{prior.name}' takes no adapters; "
                           "use --prior sd (official checkpoints) or tiny (its own OUT/lora folders)")
    try:
        prior.load_adapter(adapter.directory, object_name=object_name)
    except (ValueError, FileNotFoundError) as exc:
        raise AdapterError(f"--lora-dir {adapter.directory} does not fit prior '{prior.name}': {exc}") from exc
    return {"status": "loaded from --lora-dir", **adapter.info()}


def build_renderers(mesh: Mesh, config: DeformConfig, pictures_needed: bool):
    """(renderer of what the prior sees, in ``config.look`` from ``config.rig``, or None; renderer of
    the pictures, from the dimension's views, or None).

    The pictures reuse the prior's renderer when it has their look, views and at least their resolution.
    """
    from apap_mi import outputs

    renderer = pictures = None
    if config.runs_second_stage:
        from apap_mi.render import Renderer

        if config.look == "unlit" and config.dim == "3d" and not mesh.has_texture and mesh.colors is None:
            warnings.warn(f"mesh '{mesh.name}' has neither a texture nor vertex colours: its unlit renders are flat "
                          "silhouettes, so the prior sees nothing of its shape inside the outline; consider "
                          "look='shaded' (--look shaded)", stacklevel=4)
        renderer = Renderer(mesh, views=config.rig, resolution=config.resolution, spp=config.spp,
                            look=config.look, variant=config.variant)
    if pictures_needed:
        look = outputs.picture_look(mesh, config.look, config.dim)
        if (renderer is not None and renderer.look == look and config.picture_resolution <= renderer.resolution
                and config.rig == config.dim):  # the pictures show the dimension's own views
            pictures = renderer
        else:
            pictures = outputs.picture_renderer(mesh, config.dim, max(config.picture_resolution, config.resolution or 0),
                                                look=look, spp=config.spp, variant=config.variant)
    return renderer, pictures


def transforms_init(problem: Problem) -> torch.Tensor:
    """J_0 turned by the edit's handle rotations (:func:`apap_mi.transforms.transformed_jacobians`)."""
    from apap_mi.transforms import transformed_jacobians

    system = problem.system
    J = transformed_jacobians(problem.mesh.V, problem.mesh.F, problem.edit_used, system.J0.cpu().numpy())
    return torch.as_tensor(J, dtype=torch.float64, device=system.device)


def initial_state(problem: Problem, config: DeformConfig) -> _State:
    """J_0 of the run (Table 1's FirstStage variants, or the turned J_0) and the stage it starts in.

    The turning inits change J_0 itself, so they start every stage combination ('transforms_poisson'
    then meets the handles by the hard-constraint Poisson solve of 'poisson'); the Table 1 variants
    replace the FirstStage, so ``stages='second'`` starts from the source's J_0 whatever they say.
    """
    system, device = problem.system, problem.system.device
    if problem.edit_used.has_rotations and config.init not in TURNING_INITS:
        warnings.warn(f"the edit's handle rotations are used only with init='transforms' or 'transforms_poisson' "
                      f"(--init transforms); init={config.init!r} moves the handles by their targets alone", stacklevel=3)
    if config.init == "transforms":
        J_init = transforms_init(problem)
    elif config.init == "transforms_poisson":
        J = poisson_init(problem.mesh, problem.edit_used, system.G, system.M, J=transforms_init(problem).cpu().numpy())
        J_init = torch.as_tensor(J, dtype=torch.float64, device=device)
    elif config.init == "lh" or config.stages == "second":
        J_init = system.J0
    elif config.init == "poisson":
        J_init = torch.as_tensor(poisson_init(problem.mesh, problem.edit_used, system.G, system.M),
                                 dtype=torch.float64, device=device)
    else:
        J_init = torch.as_tensor(arap_init(problem.mesh, problem.edit_used, system.G), dtype=torch.float64, device=device)
    return _State(J=J_init, stage=1 if config.optimises_first_stage else 2, iteration=0, optimizer=None)


def prior_session(prior, config: DeformConfig):
    """The block the stages run in: the prior's :meth:`~apap_mi.prior.Prior.fixed_weights` where a
    SecondStage runs (``config.runs_second_stage``) and ``config.trace_prior``, else nothing."""
    if config.runs_second_stage and config.trace_prior and prior is not None:
        return prior.fixed_weights()
    return contextlib.nullcontext()


def optimise(run: _Run, state: _State, sds_term, gate=None) -> GateResult | None:
    """The FirstStage (L_h) and the SecondStage (L_h + L_SDS) from wherever ``state`` stands.

    ``gate(J_first)`` (see :func:`make_gate`), where given, decides before the SecondStage's first
    iteration whether it runs; returns its report (None without a gate). A run resumed within the
    SecondStage had been let through: the gate is scored again for the report (the same renders and
    noise, so the same numbers)."""
    if state.stage == 1:
        _run_stage(run, 1, run.config.iters_first, state, None)
        state.stage, state.iteration, state.optimizer = 2, 0, None
    decision = None
    second = sds_term is not None or (run.config.runs_second_stage and run.problem.structure_terms)
    if second and state.stage == 2:
        if state.J_first is None:
            state.J_first = state.J.detach().clone()
        if gate is not None:
            decision = gate(state.J_first, warn=state.iteration == 0)
            if state.iteration == 0 and not decision.runs_second_stage:
                return decision
        run.problem.system.switch_to_fast_solves()  # two full solves per iteration from here on
        _run_stage(run, 2, run.config.iters_second, state, sds_term)
    return decision


def make_gate(problem: Problem, config: DeformConfig, renderer, prior, backgrounds: int = 4, seed: int = 0):
    """The SecondStage's gate (``config.min_prior_gap``; :func:`apap_mi.trust.prior_gate`), or None when off,
    when no FirstStage runs (``--stages second``: the stage was asked for on its own, and there is no L_h
    result to judge) or when the prior has no model of the object (its class-conditional error is what
    the gate reads).

    The prior's denoising error of the source and of the L_h result, each rendered from every view of
    the rig over the same ``backgrounds`` random colours and scored with the same noise (a generator
    seeded alike for both), so that their difference is the shapes' and not the draws'."""
    if not config.runs_second_stage or not config.min_prior_gap or renderer is None:
        return None
    if not config.runs_first_stage:  # --stages second: no L_h result to judge (J_first is the source's J)
        return None
    if not getattr(prior, "knows_object", True):  # --no-skip-unknown: the trust region holds it back instead
        return None
    def error(V: torch.Tensor) -> float:
        return gate_error(V, renderer, prior, config.device, backgrounds, seed)

    def gate(J_first: torch.Tensor, warn: bool = True) -> GateResult:
        with torch.no_grad():
            V_first = problem.system.solve(J_first, problem.T_a)
        source = torch.as_tensor(problem.mesh.V, dtype=V_first.dtype, device=V_first.device)
        result = prior_gate(error(source), error(V_first), config.min_prior_gap)
        if warn and not result.runs_second_stage:
            warnings.warn(result.message(problem.mesh.name), stacklevel=4)
        return result

    return gate


def gate_error(V: torch.Tensor, renderer, prior, device, backgrounds: int = 4, seed: int = 0,
               adapted: bool = False) -> float:
    """The gate's score of a shape: the prior's denoising error of its renders from every view of the rig
    over ``backgrounds`` random colours, with a generator seeded by ``seed`` (the same noise for any V);
    without the instance adapter unless ``adapted``."""
    gen = torch.Generator().manual_seed(seed)
    colours = torch.rand(backgrounds, 3, generator=gen)
    with torch.no_grad():
        Vf = torch.as_tensor(V).detach().float()
        images = [renderer(Vf, view=v, seed=0, background=c.to(Vf.device), need_mask=False)[0].permute(2, 0, 1)
                  for v in range(renderer.num_views) for c in colours]
        extra = {"adapted": True} if adapted else {}  # a prior written before ``adapted`` existed still gates
        return float(prior.denoising_error(torch.stack(images).to(device), generator=gen, **extra))


def apply_trust_region(problem: Problem, config: DeformConfig, state: _State, renderer,
                       prior) -> tuple[TrustResult | None, str | None, np.ndarray | None]:
    """Scale the SecondStage's change of J back into the trust region around the L_h result
    (``config.trust_iou``; :mod:`apap_mi.trust`), in place, where the prior does not know the object
    (``prior.knows_object``); warns when the prior was held back.

    Returns (what the trust region did, why it was not applied, V of the final J), each None where it
    does not apply. V is V_1 + alpha (V_2 - V_1), exact by the solve's linearity in J, so the final
    result needs no further solve."""
    if not config.runs_second_stage or not config.trust_iou or state.J_first is None or renderer is None:
        return None, None, None
    if getattr(prior, "knows_object", True):
        return None, f"the prior knows '{config.object_name}'", None

    def silhouettes(V: np.ndarray) -> np.ndarray:
        Vt = torch.as_tensor(V, dtype=torch.float32)
        with torch.no_grad():
            masks = [renderer(Vt, view=v, seed=0, background=None, need_mask=True)[1] for v in range(renderer.num_views)]
        return np.stack([m.detach().cpu().numpy() > 0.5 for m in masks])

    with torch.no_grad():
        V1 = problem.system.solve(state.J_first, problem.T_a).cpu().numpy()
        V2 = problem.system.solve(state.J, problem.T_a).cpu().numpy()
    trust = trust_region(V1, V2, silhouettes, config.trust_iou)
    if not trust.held_back:
        return trust, None, V2
    state.J = state.J_first + trust.alpha * (state.J - state.J_first)
    warnings.warn(trust.message(problem.mesh.name), stacklevel=3)
    return trust, None, V1 + trust.alpha * (V2 - V1)


def _result(problem: Problem, config: DeformConfig, state: _State, safeguards: Safeguards | None = None,
            V: np.ndarray | None = None) -> Result:
    """The final solve (``V`` where already known for ``state.J``), checked (finite, of a sane size)
    before anything is written."""
    from apap_mi.checks import check_deformed

    if V is None:
        with torch.no_grad():
            V = problem.system.solve(state.J, problem.T_a).cpu().numpy()
    check_deformed(problem.mesh.V, V, what="the deformation")
    edit = problem.edit
    return Result(mesh=problem.mesh.with_vertices(V), J=state.J, edit=problem.edit_used, config=config,
                  history=state.history, seconds=state.seconds,
                  handle_error_before=handle_error(problem.mesh.V, edit.handle_ids, edit.handle_targets),
                  handle_error_after=handle_error(V, edit.handle_ids, edit.handle_targets),
                  contact_vertices=len(problem.contact_ids) if problem.contact_ids is not None and config.runs_second_stage
                  else 0,
                  mirror_planes=tuple("xyz"[axis] for axis, _ in problem.mirrors) if config.runs_second_stage else (),
                  safeguards=safeguards if safeguards is not None else Safeguards())


def framed(V: torch.Tensor) -> torch.Tensor:
    """V (N, 3) moved into its own unit box (:func:`apap_mi.geometry.mesh.unit_box`: the box's centre at the origin,
    its largest side 1), with the box's centre and scale held constant in the gradient: what ``sds_frame`` 'shape'
    renders. A source already in its unit box is unchanged."""
    box = V.detach()
    lo, hi = box.min(dim=0).values, box.max(dim=0).values
    return (V - 0.5 * (lo + hi)) / (hi - lo).max().clamp_min(1e-12)


def _make_sds_term(renderer, prior, config: DeformConfig, V_source=None):
    """L_SDS(R(V, C_i)) for a view sampled uniformly per iteration, over a random background; the prior
    is told how far the SecondStage has come (for a timestep schedule, ``SDSConfig.t_max_end``). With
    ``config.sds_variant`` 'dds', ``V_source`` (the source's vertices) is rendered from the same view over
    the same background with the same samples, as the reference of the delta denoising score, by a twin
    of ``renderer`` (:meth:`Renderer.twin`: its scene keeps the source, so no iteration rebuilds it). With
    ``config.sds_frame`` 'shape' the deformed shape is shown in its own unit box (:func:`framed`)."""
    if config.sds_variant == "dds" and V_source is None:
        raise ValueError("sds_variant 'dds' needs the source's vertices (V_source)")
    V_ref = torch.as_tensor(V_source, dtype=torch.float32) if config.sds_variant == "dds" else None
    source_renderer = renderer.twin() if V_ref is not None else None

    def sds_term(V: torch.Tensor, it: int, gen: torch.Generator, timer) -> torch.Tensor:
        view = int(torch.randint(renderer.num_views, (1,), generator=gen))
        background = torch.rand(3, generator=gen, dtype=torch.float32)
        render_seed = int(torch.randint(2**31 - 1, (1,), generator=gen))
        reference = None
        with timer("render"):
            shown = framed(V) if config.sds_frame == "shape" else V
            rgb, _ = renderer(shown.float(), view=view, seed=render_seed, background=background.to(V.device),
                              need_mask=False)
            if V_ref is not None:
                with torch.no_grad():
                    ref, _ = source_renderer(V_ref.to(V.device), view=view, seed=render_seed,
                                             background=background.to(V.device), need_mask=False)
                reference = ref.permute(2, 0, 1)[None].to(config.device)
        with timer("prior"):
            image = rgb.permute(2, 0, 1)[None].to(config.device)
            kwargs = {} if reference is None else {"reference": reference}
            L_sds = prior.sds_loss(image, generator=gen, progress=it / max(config.iters_second - 1, 1), **kwargs)
        return L_sds

    return sds_term


def train_instance_adapter(prior, renderer, V, config: DeformConfig, progress: bool) -> tuple[list[float], float]:
    """``config.lora_steps`` LoRA steps (seeded by ``config.seed``) on the renders of vertices V from every view
    of the rig over black, with their masks: (the loss of every step, seconds of training)."""
    V0 = torch.as_tensor(V, dtype=torch.float32)
    images, masks = [], []
    with torch.no_grad():
        for view in range(renderer.num_views):
            rgb, mask = renderer(V0, view=view, seed=config.seed, background=None, need_mask=True)
            images.append(rgb.permute(2, 0, 1))
            masks.append(mask[None])
    t0 = time.perf_counter()
    losses = prior.finetune(torch.stack(images).to(config.device), torch.stack(masks).to(config.device),
                            steps=config.lora_steps, generator=torch.Generator().manual_seed(config.seed),
                            progress=progress)
    return losses, time.perf_counter() - t0


def _instance_adaptation(prior, renderer, mesh: Mesh, config: DeformConfig, out: Path | None, progress: bool):
    """LoRA on renders of the source from the rig's views; cached in ``out/lora``."""
    if not prior.supports_finetune:
        return {"status": f"prior '{prior.name}' has no instance adaptation"}
    cache = out / "lora" if out is not None else None
    key = {"prior": prior.name, "steps": config.lora_steps, "seed": config.seed, "dim": config.dim,
           "resolution": config.resolution, "model": config.model, "object_name": config.object_name,
           "rig": config.rig, "spp": config.spp, "background": config.lora_background}
    if config.look != "unlit":  # the renders it trains on (keys of unlit runs stay as before)
        key["look"] = config.look
    if config.lora_scope != "attention":  # the layers it adapts (keys of attention-only adapters stay as before)
        key["scope"] = config.lora_scope
    if cache is not None and (cache / "apap_mi_cache.json").is_file():
        if json.loads((cache / "apap_mi_cache.json").read_text()) == key:
            prior.load_adapter(cache)
            return {"status": "loaded from cache", "dir": str(cache), **key}
    losses, seconds = train_instance_adapter(prior, renderer, mesh.V, config, progress)
    info = {"status": "trained", "seconds": seconds, "loss_first": losses[0] if losses else None,
            "loss_last": losses[-1] if losses else None, **key}
    if cache is not None:
        prior.save_adapter(cache)
        (cache / "apap_mi_cache.json").write_text(json.dumps(key, indent=2))
        info["dir"] = str(cache)
    return info
