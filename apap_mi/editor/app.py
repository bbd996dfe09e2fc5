"""The browser editor on viser: the view and the panel around an :class:`~apap_mi.editor.model.EditModel`.

The scene holds one GLB per layer (the source, and the APAP / L_h only / ARAP results once run), the
picks as spheres (handles red, anchors blue, the selected one yellow; a translucent sphere of the region
radius around each) and a gizmo per handle target. Every callback takes the app's lock and turns a
:class:`~apap_mi.errors.UserError` into a message in the panel: nothing the user does stops the server.
"""

from __future__ import annotations

import contextlib
import io
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from apap_mi.edit import DEFAULT_REGION_RADIUS
from apap_mi.editor.display import MeshGLB
from apap_mi.editor.jobs import RUN_FOLDERS, Progress, RunSpec, Worker, prepare_run
from apap_mi.editor.model import MODES, EditModel, ray_pick
from apap_mi.editor.settings import initial_value, panel_settings, parse_settings
from apap_mi.errors import UserError
from apap_mi.geometry.mesh import Mesh

LAYERS = {"source": "source", "apap": "APAP", "lh": "L_h only", "arap": "ARAP"}
"""Layer key -> its name in the view (the results' keys are those of :data:`RUN_FOLDERS`)."""
SIDE_BY_SIDE = "side by side"
EDIT_ACTIONS = ("Undo", "Redo", "Delete", "Clear")
"""The buttons of the edit row (one viser button group)."""
SPACING = 1.15
"""Distance between the layers side by side (the mesh fits in the unit cube)."""
MARKER_RADIUS = 0.011
HANDLE, ANCHOR, SELECTED, TARGET = (220, 40, 40), (40, 90, 230), (250, 200, 0), (255, 140, 0)
PANEL_SHIFT = 0.3
"""The view centres this many mesh sizes right of the mesh, so that the panel (on the right) leaves it free."""
FOV_2D = 0.15
"""Vertical field of view (radians) of the view of a 2D mesh: a narrow one, from far, is nearly orthographic."""


def default_out(mesh_path: Path) -> Path:
    """The editor's folder when ``--out`` is not given."""
    return Path("out") / "edit" / Path(mesh_path).stem


@dataclass
class _Layer:
    V: np.ndarray
    node: object
    label: object | None = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


class EditorApp:
    """A viser server showing ``mesh_path`` with an editor for its edit; ``stop()`` ends it.

    Args:
        mesh_path: the mesh file (any format :func:`~apap_mi.geometry.load_mesh` reads).
        edit_path: an edit JSON to start from, or None.
        out: the folder of ``edit.json`` and the runs (:data:`~apap_mi.editor.jobs.RUN_FOLDERS`).
        overrides: DeformConfig fields as command-line flags set them: the panel starts from those it shows,
            the others apply to every run.
    """

    def __init__(self, mesh_path: Path, edit_path: Path | None = None, out: Path | None = None,
                 host: str = "127.0.0.1", port: int = 8080, overrides: dict | None = None):
        self._lock = threading.RLock()
        self._stopped = False
        self._out_given = out
        self.overrides = dict(overrides or {})
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own box of URLs: the command prints its line
            self.server = viser.ViserServer(host=host, port=port, label="apap-mi edit", verbose=False)
        self.server.scene.set_up_direction("+y")
        # No environment map: the meshes are unlit where they have colours, and its prefiltering costs a
        # software renderer (a browser without GPU, as over some remote desktops) half a minute per page.
        self.server.scene.configure_environment_map(None)
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        self.server.scene.add_light_ambient("/ambient", intensity=1.5)  # the markers' colours from every side
        self.worker = Worker(self._on_preview, self._on_progress, self._on_done)
        self.mesh: Mesh | None = None
        self.mesh_path: Path | None = None
        self.model: EditModel | None = None
        self.layers: dict[str, _Layer] = {}
        self.previews = {k: 0 for k in RUN_FOLDERS}
        """Mesh updates sent to the view per result layer (live preview and final)."""
        self._markers: list[tuple[str, int, object]] = []  # (kind, k, sphere) per pick
        self._nodes: list = []  # every other node of the picks (region spheres, gizmos, target dots)
        self._dots: list = []  # the target dot of each handle
        self._arrows = None
        self._build_panel(mesh_path, edit_path)
        try:
            self.load_mesh(Path(mesh_path), Path(edit_path) if edit_path else None)
        except BaseException:  # no half-started server: the caller reports the error
            self.server.stop()
            raise

    # -- lifecycle -------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def out(self) -> Path:
        return self._out_given if self._out_given is not None else default_out(self.mesh_path)

    def stop(self) -> None:
        """Stop a run at its next iteration (resumable), then the server."""
        self.worker.stop()
        self.worker.join(30)
        with self._lock:
            self._stopped = True  # the callbacks that come as the clients disconnect find no one to tell
        self.server.stop()

    # -- the panel -------------------------------------------------------------------------------

    def _build_panel(self, mesh_path: Path, edit_path: Path | None) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")
        self.status = gui.add_markdown("")
        buttons, groups = {}, {}
        with gui.add_folder("Edit"):
            self.info = gui.add_markdown("")
            self.mode = gui.add_dropdown("click adds", MODES, initial_value=MODES[0],
                                         hint="What a click on the surface adds; a click on a pick selects it.")
            self.radius = gui.add_number("region radius", DEFAULT_REGION_RADIUS, min=0.0, step=0.005,
                                         hint="r: region handles/anchors gather the vertices within r of the pick "
                                              "(normalised units); the translucent spheres show it.")
            groups["edit"] = gui.add_button_group("", EDIT_ACTIONS, hint="Undo, Redo; Delete the selected pick; "
                                                  "Clear every pick")
            buttons["save"] = gui.add_button("Save edit", icon=viser.Icon.DEVICE_FLOPPY,
                                             hint="write edit.json (what `apap-mi deform --edit` reads) to the "
                                                  "output folder")
        with gui.add_folder("Settings"):
            self._build_settings(gui)
        with gui.add_folder("Run"):
            buttons["run"] = gui.add_button("Run APAP", color="green", icon=viser.Icon.PLAYER_PLAY,
                                            hint="Alg. 1 with these settings; the view follows the optimisation")
            buttons["stop"] = gui.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP,
                                             hint="stop at the next iteration, leaving a run that Resume or "
                                                  "`apap-mi deform --resume` finishes")
            buttons["resume"] = gui.add_button("Resume", icon=viser.Icon.PLAYER_SKIP_FORWARD, hint="continue the stopped run")
            buttons["L_h only"] = gui.add_button("L_h only", hint="the FirstStage alone (no prior): a quick comparison")
            buttons["ARAP"] = gui.add_button("ARAP", hint="the ARAP baseline: an instant comparison")
            self.progress = gui.add_progress_bar(0.0)
            self.show = gui.add_dropdown("show", [LAYERS["source"]], initial_value=LAYERS["source"],
                                         hint="which mesh the view shows; side by side: all of them")
        with gui.add_folder("Files", expand_by_default=False):
            self.mesh_field = gui.add_text("mesh", str(mesh_path))
            buttons["load mesh"] = gui.add_button("Load mesh")
            self.edit_field = gui.add_text("edit", str(edit_path or ""))
            buttons["load edit"] = gui.add_button("Load edit")
            self.out_info = gui.add_markdown("")
        actions = {"Undo": self.undo, "Redo": self.redo, "Delete": self.delete_selected, "Clear": self.clear,
                   "save": self.save, "run": lambda: self.start("apap"), "stop": self.stop_run,
                   "resume": self.resume, "L_h only": lambda: self.start("lh"), "ARAP": lambda: self.start("arap"),
                   "load mesh": lambda: self.load_mesh(Path(self.mesh_field.value.strip())),
                   "load edit": lambda: self.load_edit(Path(self.edit_field.value.strip()))}
        for name, handle in buttons.items():
            handle.on_click(self._guarded(actions[name]))
        for handle in groups.values():
            handle.on_click(lambda event: self._guarded(actions[event.target.value])())
        self.buttons, self.groups = buttons, groups
        self._controls = {**{n: (h, True) for n, h in buttons.items()},
                          **{a: (groups["edit"], a) for a in EDIT_ACTIONS}}
        self.mode.on_update(self._guarded(lambda: self.model.set_mode(self.mode.value)))
        self.radius.on_update(self._guarded(self._set_radius))
        self.show.on_update(self._guarded(self._arrange))
        self._set_buttons()

    def _build_settings(self, gui) -> None:
        """One input per panel setting (DeformConfig's fields), preset by a command-line flag if given."""
        self.settings = panel_settings()
        self.inputs = {}
        for s in self.settings:
            value = initial_value(s, self.overrides.get(s.name))  # a command-line flag, or the default
            if s.kind == "choice":
                h = gui.add_dropdown(s.name, s.choices, initial_value=value, hint=s.hint)
            elif s.kind == "bool":
                h = gui.add_checkbox(s.name, value, hint=s.hint)
            elif s.kind in ("int", "float"):
                h = gui.add_number(s.name, value, step=1 if s.kind == "int" else None, hint=s.hint)
            else:
                h = gui.add_text(s.name, value, hint=s.hint)
            self.inputs[s.name] = h

    def press(self, name: str) -> None:
        """Press a button of the panel through viser, as a click in the browser does (``'run'``, ``'Undo'``...)."""
        handle, value = self._controls[name]
        handle.value = value

    def _guarded(self, action):
        """A viser callback running ``action`` under the lock; errors become the panel's status."""

        def callback(_event=None):
            with self._lock:
                if self._stopped:
                    return
                try:
                    action()
                except UserError as exc:
                    self.say(str(exc), error=True)
                except Exception as exc:  # a bug: keep serving, show it, print the traceback
                    traceback.print_exc()
                    self.say(f"internal error ({type(exc).__name__}: {exc}); the traceback is in the terminal",
                             error=True)

        return callback

    def say(self, message: str, error: bool = False) -> None:
        """Show ``message`` at the top of the panel (after **Error:** when ``error``)."""
        self.last_message, self.last_error = message, error
        text = message.replace("\n", " ")
        self.status.content = f"**Error:** {text}" if error else text

    def _refresh_info(self) -> None:
        p = self.model.picks
        sel = f"; selected: {self.model.selected[0]} {self.model.selected[1] + 1}" if self.model.selected else ""
        self.info.content = (f"**{self.mesh.name}**: {len(self.mesh.V)} vertices, {'2D' if self.mesh.is_planar else '3D'}. "
                             f"{len(p.handles)} handles, {len(p.anchors)} anchors{sel}.")
        self.out_info.content = f"Output folder: `{self.out}`"
        if self.radius.value != p.region_radius:
            self.radius.value = p.region_radius

    def _set_buttons(self) -> None:
        busy = self.worker.busy
        for name in ("run", "L_h only", "ARAP", "load mesh", "load edit"):
            self.buttons[name].disabled = busy
        self.buttons["stop"].disabled = not busy
        self.buttons["resume"].disabled = busy or self.worker.stopped is None

    # -- mesh and edit ---------------------------------------------------------------------------

    def load_mesh(self, path: Path, edit_path: Path | None = None) -> None:
        """Show the mesh at ``path`` with a new, empty edit (or ``edit_path``'s)."""
        from apap_mi.edit import read_edit_json
        from apap_mi.geometry import load_mesh

        if self.worker.busy:
            raise UserError("a run is in progress: stop it before loading another mesh")
        with self._lock:
            try:  # a bad mesh or edit raises before anything shown changes
                mesh = load_mesh(path)
                edit = read_edit_json(edit_path, mesh) if edit_path is not None else None
                model = EditModel(mesh, edit)
            except UserError as exc:
                raise UserError(f"could not load {path.name}: {exc}") from exc
            model.set_mode(self.mode.value)
            self.mesh, self.mesh_path, self.model = mesh, Path(path), model
            self.worker.stopped = None
            self._glb = MeshGLB(mesh)
            for layer in list(self.layers):
                self._remove_layer(layer)
            self._add_layer("source", mesh.V)
            self.show.options = [LAYERS["source"]]
            self.show.value = LAYERS["source"]
            self._frame_camera()
            self._draw_picks()
            self._refresh_info()
            self.progress.value = 0.0
            repairs = f" (repairs: {'; '.join(mesh.log)})" if mesh.log else ""
            also = f" with {edit_path}" if edit_path is not None else ""
            self.say(f"Loaded {path}{also}{repairs}. Click the surface to add a {self.model.mode}.")

    def load_edit(self, path: Path) -> None:
        from apap_mi.edit import read_edit_json

        self.model.load(read_edit_json(path, self.mesh))
        self._draw_picks()
        self._refresh_info()
        self.say(f"Loaded {path}: {len(self.model.picks.handles)} handles, {len(self.model.picks.anchors)} anchors.")

    def save(self) -> Path:
        path = self.model.save(self.out / "edit.json")
        self.say(f"Saved {path}; run it with: apap-mi deform {self.mesh_path} --edit {path} --out DIR")
        return path

    def undo(self) -> None:
        if not self.model.undo():
            raise UserError("nothing to undo")
        self._draw_picks()
        self._refresh_info()
        self.say("undone")

    def redo(self) -> None:
        if not self.model.redo():
            raise UserError("nothing to redo")
        self._draw_picks()
        self._refresh_info()
        self.say("redone")

    def delete_selected(self) -> None:
        self.say(self.model.delete_selected())
        self._draw_picks()
        self._refresh_info()

    def clear(self) -> None:
        self.model.clear()
        self._draw_picks()
        self._refresh_info()
        self.say("cleared every pick (Undo brings them back)")

    def _set_radius(self) -> None:
        self.model.set_region_radius(self.radius.value)
        self._draw_picks()

    def click(self, layer: str, ray_origin, ray_direction) -> str | None:
        """A click on ``layer``'s mesh along a ray (world coordinates): pick the vertex it hits."""
        with self._lock:
            L = self.layers[layer]
            hit = ray_pick(L.V + L.offset, self.mesh.F, ray_origin, ray_direction)
            if hit is None:
                return None
            message = self.model.click(hit[0])
            self._draw_picks()
            self._refresh_info()
            self.say(message)
            return message

    # -- runs ------------------------------------------------------------------------------------

    def panel_overrides(self) -> dict:
        """The DeformConfig fields to set: the panel's, and the app's ``overrides`` of the fields it does not show."""
        others = {k: v for k, v in self.overrides.items() if k not in self.inputs}
        return {**others, **parse_settings({n: h.value for n, h in self.inputs.items()}, self.settings)}

    def start(self, kind: str) -> RunSpec:
        """Start a run of ``kind`` ('apap', 'lh', 'arap') in the worker; the view shows its layer."""
        spec = prepare_run(kind, self.model.to_json(), self.mesh_path, self.out, self.panel_overrides())
        self.worker.start(spec, self.mesh)
        self._set_buttons()
        self.say(f"{LAYERS[kind]}: started in {spec.run_dir}")
        return spec

    def resume(self) -> None:
        spec = self.worker.stopped
        if spec is None:
            raise UserError("no stopped run to resume: Stop a run first")
        self.worker.start(spec, self.mesh, resume=True)
        self._set_buttons()
        self.say(f"{LAYERS[spec.kind]}: resuming {spec.run_dir}")

    def stop_run(self) -> None:
        if not self.worker.stop():
            raise UserError("nothing is running")
        self.say("stopping at the next iteration...")

    def _on_preview(self, kind: str, V: np.ndarray) -> None:
        with self._lock:
            if self._stopped:
                return
            if kind not in self.layers:
                self._add_layer(kind, V)
                self.show.options = [LAYERS[k] for k in LAYERS if k in self.layers] + [SIDE_BY_SIDE]
                if self.show.value != SIDE_BY_SIDE:
                    self.show.value = LAYERS[kind]
            else:
                self.layers[kind].V = V
                self.layers[kind].node.glb_data = self._glb.glb(V)
            self.previews[kind] += 1
            if self._shown() == kind:
                self._place_picks()

    def _on_progress(self, p: Progress) -> None:
        with self._lock:
            if self._stopped:
                return
            self.progress.value = 100.0 * p.done / p.total if p.total else 0.0
            self.say(f"{LAYERS[p.kind]}: {p.message}" + (f" ({p.done}/{p.total})" if p.total else ""))

    def _on_done(self, kind: str, message: str, error: bool) -> None:
        with self._lock:
            if self._stopped:
                return
            self.say(f"{LAYERS[kind]}: {message}", error=error)
            if not error and self.worker.stopped is None:
                self.progress.value = 100.0
        # the worker thread is still alive while it calls this: set the buttons once it has ended
        threading.Thread(target=self._buttons_after_worker, daemon=True).start()

    def _buttons_after_worker(self) -> None:
        self.worker.join(10)
        with self._lock:
            if not self._stopped:
                self._set_buttons()

    # -- the scene -------------------------------------------------------------------------------

    def _add_layer(self, kind: str, V: np.ndarray) -> None:
        node = self.server.scene.add_glb(f"/layers/{kind}", self._glb.glb(V), cast_shadow=False, receive_shadow=False)
        node.on_click(lambda event, k=kind: self._guarded(lambda: self.click(k, event.ray_origin, event.ray_direction))())
        label = self.server.scene.add_label(f"/layers/{kind}/label", LAYERS[kind], position=(0.0, 0.62, 0.0),
                                            visible=False)
        self.layers[kind] = _Layer(V=np.asarray(V, dtype=np.float64), node=node, label=label)
        self._arrange()

    def _remove_layer(self, kind: str) -> None:
        layer = self.layers.pop(kind)
        layer.label.remove()
        layer.node.remove()

    def _shown(self) -> str:
        """The layer the picks are drawn on: the one shown, or the source side by side."""
        names = {v: k for k, v in LAYERS.items()}
        return names.get(self.show.value, "source")

    def _arrange(self) -> None:
        """Show the layer that ``show`` names at the origin, or every layer in a row."""
        side = self.show.value == SIDE_BY_SIDE
        shown = self._shown()
        for i, (kind, layer) in enumerate((k, self.layers[k]) for k in LAYERS if k in self.layers):
            layer.offset = np.array([SPACING * i if side else 0.0, 0.0, 0.0])
            layer.node.position = tuple(layer.offset)
            layer.node.visible = side or kind == shown
            layer.label.visible = side
        if side:
            # a row is wider than high: frame its width, which the view (wider than high) fits in less height
            self._frame_camera(center=np.array([SPACING * (len(self.layers) - 1) / 2, 0.0, 0.0]),
                               size=0.8 * SPACING * len(self.layers))
        self._place_picks()

    def _frame_camera(self, center: np.ndarray | None = None, size: float = 1.0) -> None:
        """Look at ``center`` (default: the origin) so a width ``size`` fits left of the panel.

        A 2D mesh is seen head-on from far with a narrow field of view: nearly orthographic.
        """
        center = np.zeros(3) if center is None else center
        up = np.array([0.0, 1.0, 0.0])
        if self.mesh.is_planar:  # the view is 1.3 sizes high
            fov, direction, height = FOV_2D, np.array([0.0, 0.0, 1.0]), 1.3
        else:  # from the front right, above; higher, for the near side looks bigger
            fov, direction, height = 0.8, np.array([0.8, 0.6, 1.5]) / np.linalg.norm([0.8, 0.6, 1.5]), 2.0
        distance = 0.5 * height * size / np.tan(fov / 2)
        right = np.cross(-direction, up)
        look_at = center + PANEL_SHIFT * size * right / np.linalg.norm(right)
        cameras = [self.server.initial_camera] + [c.camera for c in self.server.get_clients().values()]
        for cam in cameras:
            cam.fov = fov
            cam.look_at = tuple(look_at)
            cam.position = tuple(look_at + distance * direction)
        self.server.initial_camera.up = tuple(up)
        for client in self.server.get_clients().values():
            client.camera.up_direction = tuple(up)

    def _pick_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the handles and the anchors are drawn: on the layer shown, at its offset."""
        p = self.model.picks
        layer = self.layers[self._shown()] if self._shown() in self.layers else self.layers["source"]
        H = layer.V[[h.vertex for h in p.handles]].reshape(-1, 3) + layer.offset
        A = layer.V[list(p.anchors)].reshape(-1, 3) + layer.offset
        return H, A

    def _draw_picks(self) -> None:
        """Draw every pick again (after a change of the picks themselves)."""
        scene = self.server.scene
        for node in self._nodes + [m for _, _, m in self._markers]:  # children before their parents
            node.remove()
        self._markers, self._nodes, self._dots = [], [], []
        p, sel = self.model.picks, self.model.selected
        for kind, picks, color in (("handle", p.handles, HANDLE), ("anchor", p.anchors, ANCHOR)):
            for k in range(len(picks)):
                c = SELECTED if sel == (kind, k) else color
                node = scene.add_icosphere(f"/picks/{kind}_{k}", radius=MARKER_RADIUS, color=c, subdivisions=2,
                                           cast_shadow=False, receive_shadow=False)
                node.on_click(lambda _e, s=(kind, k): self._guarded(lambda: self._select(s))())
                self._markers.append((kind, k, node))
                if p.region_radius > 0:  # a child: it follows the marker
                    self._nodes.append(scene.add_icosphere(
                        f"/picks/{kind}_{k}/region", radius=p.region_radius, color=c, opacity=0.3,
                        subdivisions=2, cast_shadow=False, receive_shadow=False))
        planar = self.mesh.is_planar
        for k, h in enumerate(p.handles):
            gizmo = scene.add_transform_controls(
                f"/targets/handle_{k}", scale=0.15, position=h.target, disable_rotations=True,
                active_axes=(True, True, not planar), disable_sliders=planar, depth_test=False)
            gizmo.on_update(lambda event, k=k: self._guarded(lambda: self._drag(k, event))())
            dot = scene.add_icosphere(f"/targets/handle_{k}/dot", radius=0.7 * MARKER_RADIUS, color=TARGET,
                                      subdivisions=2, cast_shadow=False, receive_shadow=False)
            self._nodes += [dot, gizmo]
            self._dots.append(dot)
        self._place_picks()

    def _place_picks(self) -> None:
        """Move the pick markers onto the layer shown and redraw the arrows to the targets."""
        if self.model is None:
            return
        H, A = self._pick_positions()
        for kind, k, node in self._markers:
            node.position = tuple((H if kind == "handle" else A)[k])
        for dot, h, P in zip(self._dots, self.model.picks.handles, H):
            dot.visible = bool(np.linalg.norm(np.asarray(h.target) - P) > MARKER_RADIUS)  # not over its own marker
        if self._arrows is not None:
            self._arrows.remove()
            self._arrows = None
        if len(H):
            targets = np.array([h.target for h in self.model.picks.handles]).reshape(-1, 3)
            self._arrows = self.server.scene.add_line_segments(
                "/arrows", np.stack([H, targets], axis=1).astype(np.float32), TARGET, thickness=3.0,
                thickness_units="screen")

    def _select(self, selection) -> None:
        self.model.select(selection)
        self._draw_picks()
        self._refresh_info()
        self.say(f"selected {selection[0]} {selection[1] + 1}: Delete removes it")

    def _drag(self, k: int, event) -> None:
        """A gizmo moved: the handle's target follows (one undo step per drag)."""
        if k >= len(self.model.picks.handles):
            return
        self.model.set_target(k, event.target.position, record=event.phase == "start")
        if event.phase == "end":
            t = self.model.picks.handles[k].target
            if self.mesh.is_planar:
                event.target.position = t  # back into the plane
            self.say(f"handle {k + 1} target: ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f})")
        self._place_picks()
