"""The editor's runs: folders as ``apap-mi deform`` and ``apap-mi arap`` leave them, in a worker thread.

Each run gets a folder under the editor's ``--out`` (:data:`RUN_FOLDERS`) holding a copy of the edit
(``edit.json``) and, for a deformation, the ``command.json`` of the equivalent ``apap-mi deform`` command,
so ``apap-mi deform --resume FOLDER`` finishes a run the editor stopped. The run itself reads the edit
back from that file, as ``deform --edit`` does: the editor's result is the command line's.
"""

from __future__ import annotations

import argparse
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from apap_mi.config import DeformConfig
from apap_mi.edit import EditError, read_edit_json
from apap_mi.errors import UserError
from apap_mi.geometry.mesh import Mesh

RUN_FOLDERS = {"apap": "apap", "lh": "lh_only", "arap": "arap"}
"""Run kind -> its folder under ``--out``: Alg. 1 with the panel's settings, L_h only, the ARAP baseline."""

EDIT_FILE = "edit.json"

PREVIEW_SECONDS = 0.25
"""Least time between two live-preview updates of the view (the mesh is sent to the browser each time)."""


def deform_args(mesh_path: Path, edit_path: Path, run_dir: Path, overrides: dict) -> argparse.Namespace:
    """The arguments ``apap-mi deform MESH --edit EDIT --out RUN_DIR`` plus one flag per override would parse to."""
    from apap_mi.commands import deform as deform_command

    parser = argparse.ArgumentParser(prog="apap-mi")
    deform_command.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["deform", str(mesh_path), "--edit", str(edit_path), "--out", str(run_dir)])
    for name, value in overrides.items():
        if not hasattr(args, name):
            raise EditError(f"{name} is not a setting of apap-mi deform")
        setattr(args, name, value)
    return args


@dataclass(frozen=True)
class RunSpec:
    """One run of the editor: what it runs and where it writes."""

    kind: str
    """A key of :data:`RUN_FOLDERS`."""
    run_dir: Path
    config: DeformConfig
    """As ``apap-mi deform`` builds it from the same flags."""


def prepare_run(kind: str, edit_json: dict, mesh_path: Path, out: Path, overrides: dict) -> RunSpec:
    """Write ``out/<folder>/edit.json`` (and ``command.json`` for a deformation); the settings are checked first.

    ``edit_json``: the edit in its file form (:meth:`EditModel.to_json`). L_h only is the same command with
    ``--stages first``.
    """
    from apap_mi.commands.deform import _remember_command, config_from_args
    from apap_mi.outputs import atomic_write_json

    if kind not in RUN_FOLDERS:
        raise EditError(f"unknown run {kind!r}; one of {', '.join(RUN_FOLDERS)}")
    run_dir = Path(out) / RUN_FOLDERS[kind]
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError(f"{run_dir} is a file; give --out a folder where the editor may write its runs")
    overrides = {**overrides, "stages": "first"} if kind == "lh" else dict(overrides)
    args = deform_args(Path(mesh_path).resolve(), (run_dir / EDIT_FILE).resolve(), run_dir, overrides)
    config = config_from_args(args).validate()  # a bad setting fails before anything is written
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / EDIT_FILE, edit_json)
    if kind != "arap":
        _remember_command(args)
    return RunSpec(kind, run_dir, config)


def iterations_of(config: DeformConfig, mesh: Mesh, edit) -> tuple[int, int]:
    """(M, N): the iterations of each stage a run of ``config`` makes (0 for a stage it skips, as
    ``deform.skipped_second_stage`` will: the preset's skip, or an object the embedded prior has no category for)."""
    c = config.resolved(mesh, edit)
    first = c.iters_first if c.optimises_first_stage else 0  # as deform's initial_state
    skips = c.preset_skips_second_stage or (c.skip_unknown and not _prior_knows(c))
    return first, (c.iters_second if c.runs_second_stage and not skips else 0)


def _prior_knows(config: DeformConfig) -> bool:
    """Whether the run's prior will know the object (``Prior.knows_object``), without loading it: the embedded
    prior matches the object name against its weights' categories; Stable Diffusion knows every object."""
    from apap_mi.options import EMBEDDED_PRIORS

    if config.prior not in EMBEDDED_PRIORS:
        return True
    from apap_mi.prior.exemplar import exemplar_categories
    from apap_mi.prior.tiny import categories_of, match_category

    categories = (exemplar_categories if config.prior == "exemplar" else categories_of)(config.model)
    return match_category(config.object_name, categories) is not None


@dataclass
class Progress:
    """What the panel shows of a running job."""

    kind: str
    done: int = 0
    total: int = 0
    stage: int = 0
    message: str = ""


class Worker:
    """Runs one job at a time in a thread; the view hears of it through the callbacks.

    ``on_preview(kind, V)`` gets (N, 3) positions every :data:`PREVIEW_SECONDS` at most and at the end;
    ``on_progress(Progress)`` after every preview and when a phase starts; ``on_done(kind, message,
    error)`` once, with ``error`` True when the job failed (the message then says why).
    """

    def __init__(self, on_preview: Callable, on_progress: Callable, on_done: Callable):
        self.on_preview, self.on_progress, self.on_done = on_preview, on_progress, on_done
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.stopped: RunSpec | None = None
        """The deformation that Stop interrupted (its folder resumes), until another run starts."""

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def stop(self) -> bool:
        """Ask the running deformation to stop at the next iteration; False when nothing runs."""
        if not self.busy:
            return False
        self._stop.set()
        return True

    def start(self, spec: RunSpec, mesh: Mesh, resume: bool = False) -> None:
        if self.busy:
            raise EditError("a run is in progress: wait for it, or press Stop")
        self._stop.clear()
        target = self._arap if spec.kind == "arap" else self._deform
        self._thread = threading.Thread(target=self._guarded, args=(target, spec, mesh, resume), daemon=True,
                                        name=f"apap-mi editor {spec.kind}")
        self._thread.start()

    def _guarded(self, target, spec: RunSpec, mesh: Mesh, resume: bool) -> None:
        """Run ``target``; whatever it raises ends in ``on_done`` with the message, never in the server."""
        try:
            message = target(spec, mesh, resume)
        except UserError as exc:
            self.on_done(spec.kind, str(exc), True)
        except KeyboardInterrupt:  # StopRequested: deform saved state.pt at the last iteration
            self.stopped = spec
            self.on_done(spec.kind, f"stopped; Resume continues it, or: apap-mi deform --resume {spec.run_dir}", False)
        except Exception as exc:  # a bug: keep the server, show the message, print the traceback
            traceback.print_exc()
            self.on_done(spec.kind, f"internal error ({type(exc).__name__}: {exc}); the traceback is in the terminal", True)
        else:
            self.on_done(spec.kind, message, False)

    def _deform(self, spec: RunSpec, mesh: Mesh, resume: bool) -> str:
        from apap_mi.deform import deform

        edit = read_edit_json(spec.run_dir / EDIT_FILE, mesh)
        first, second = iterations_of(spec.config, mesh, edit)
        progress = Progress(spec.kind, total=first + second, message="preparing (prior, renderers, LoRA)")
        self.on_progress(progress)
        if not resume:
            self.stopped = None
        last = [0.0]

        def on_iteration(stage: int, iteration: int, V) -> bool:
            progress.stage, progress.done = stage, (iteration if stage == 1 else first + iteration)
            now = time.perf_counter()
            if now - last[0] >= PREVIEW_SECONDS or progress.done == progress.total:
                last[0] = now
                progress.message = f"stage {stage}, iteration {iteration}"
                self.on_preview(spec.kind, V.detach().cpu().numpy().astype(np.float64))
                self.on_progress(progress)
            return self._stop.is_set()

        result = deform(mesh, edit, spec.config, out_dir=spec.run_dir, resume=resume, progress=False,
                        on_iteration=on_iteration)
        self.stopped = None
        self.on_preview(spec.kind, result.mesh.V)
        return (f"done: handle error {result.handle_error_before:.4f} -> {result.handle_error_after:.4f} "
                f"(normalised units); wrote {spec.run_dir}")

    def _arap(self, spec: RunSpec, mesh: Mesh, resume: bool) -> str:
        from apap_mi.baselines import run_arap_to_folder

        edit = read_edit_json(spec.run_dir / EDIT_FILE, mesh)
        self.on_progress(Progress("arap", message=f"ARAP, writing {spec.run_dir}"))
        result, report = run_arap_to_folder(mesh, edit, spec.run_dir, resolution=spec.config.picture_resolution,
                                            config=spec.config)  # the regions the APAP run uses
        self.on_preview("arap", result.V)
        return (f"handle error {report['handle_error_before']:.4f} -> {report['handle_error_after']:.4f}; "
                f"wrote {spec.run_dir}")
