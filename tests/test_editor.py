"""`apap-mi edit` without a browser: the editor's model (picks, undo, the edit JSON, clicks as rays), its
settings, and the viser server driven through viser's Python API (buttons pressed as a click does)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

from apap_mi.cli import main as cli
from apap_mi.config import DeformConfig, field_docs
from apap_mi.edit import EditError, read_edit_json
from apap_mi.editor.model import EditModel, ray_pick, ray_triangle_hits
from apap_mi.editor.settings import panel_settings, parse_settings
from apap_mi.errors import ConfigError
from apap_mi.geometry import Mesh, load_mesh, normalize, save_obj
from apap_mi.options import PRIORS
from conftest import grid_mesh
from test_editor_browser import wait_until

H, A = 76, 4  # on grid_mesh(8): a vertex of the top row and one of the bottom row


@pytest.fixture
def mesh_file(tmp_path):
    """A textured planar grid as an OBJ whose units differ from the unit square (scaled and moved)."""
    m = grid_mesh(8, jitter=0.2)
    m = m.with_vertices(m.V * 3.0 + [1.0, -2.0, 0.0])
    save_obj(m, tmp_path / "mesh.obj", input_units=False)
    return tmp_path / "mesh.obj"


# ----------------------------------------------------------------------------------------------
# The model


def test_clicks_add_picks_select_delete_undo_redo():
    m = grid_mesh(8)
    model = EditModel(m)
    assert "added handle 1" in model.click(H)
    assert model.picks.handles[0].vertex == H and np.allclose(model.picks.handles[0].target, m.V[H])
    model.set_mode("anchor")
    model.click(A)
    model.click(A + 1)
    assert model.picks.anchors == (A, A + 1)
    assert model.click(H).startswith("selected handle 1")  # a pick is selected, not added twice
    assert len(model.picks.handles) == 1 and model.selected == ("handle", 0)
    model.set_target(0, m.V[H] + [0.0, 0.2, 0.7])
    assert model.picks.handles[0].target[2] == 0.0  # a 2D target stays in the plane
    model.select(("anchor", 1))
    assert model.delete_selected() == "deleted anchor 2"
    assert model.picks.anchors == (A,)
    assert model.undo() and model.picks.anchors == (A, A + 1)
    assert model.undo() and np.allclose(model.picks.handles[0].target, m.V[H])  # the target move
    assert model.redo() and model.picks.handles[0].target[1] == pytest.approx(m.V[H, 1] + 0.2)
    # a drag: one undo step for all its updates
    for dy in (0.1, 0.2, 0.3):
        model.set_target(0, m.V[H] + [0.0, dy, 0.0], record=dy == 0.1)
    model.undo()
    assert model.picks.handles[0].target[1] == pytest.approx(m.V[H, 1] + 0.2)
    model.clear()
    assert model.picks.handles == () and model.undo() and len(model.picks.handles) == 1
    with pytest.raises(EditError, match="out of range"):
        model.click(len(m.V))
    with pytest.raises(EditError, match="already handle 1"):
        model.add_anchor(H)
    with pytest.raises(EditError, match="nothing is selected"):
        model.delete_selected()


def test_an_incomplete_edit_says_what_is_missing():
    model = EditModel(grid_mesh(8))
    with pytest.raises(EditError, match="no handles"):
        model.to_json()
    model.click(H)
    with pytest.raises(EditError, match="no anchors"):
        model.to_json()


def test_saved_edit_is_what_deform_reads(mesh_file, tmp_path):
    """Positions in the file's units snap back to the same vertices; the targets come back as set."""
    from apap_mi.commands._common import load_inputs
    from apap_mi.commands.deform import add_parser
    import argparse

    m = load_mesh(mesh_file)
    assert not np.allclose(m.normalization.scale, 1.0)  # the file's units are not the normalised ones
    model = EditModel(m)
    model.click(H)
    model.set_target(0, m.V[H] + [0.05, 0.15, 0.0])
    model.set_mode("anchor")
    for v in (A, A + 2):
        model.click(v)
    model.set_region_radius(0.02)
    path = model.save(tmp_path / "edit.json")
    data = json.loads(path.read_text())
    assert np.allclose(data["handles"][0]["position"], m.normalization.to_input(m.V[H]))
    # read as `apap-mi deform MESH --edit edit.json` reads it
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["deform", str(mesh_file), "--edit", str(path), "--out", str(tmp_path / "run")])
    mesh, edit = load_inputs(args)
    expected = model.to_edit()
    assert edit.handle_ids.tolist() == [H] and edit.anchor_ids.tolist() == [A, A + 2]
    np.testing.assert_allclose(edit.handle_targets, expected.handle_targets, atol=1e-12)
    np.testing.assert_allclose(edit.anchor_targets, mesh.V[[A, A + 2]], atol=0)
    assert edit.region_radius == 0.02
    reloaded = EditModel(mesh, read_edit_json(path, mesh))
    assert [h.vertex for h in reloaded.picks.handles] == [H] and reloaded.picks.anchors == (A, A + 2)
    np.testing.assert_allclose(reloaded.picks.handles[0].target, model.picks.handles[0].target, atol=1e-12)


def test_handle_rotations_go_through_the_model_to_the_edit_json_and_back(mesh_file, tmp_path):
    """A handle's rotation, pivot and radius: set (undoable), validated, saved in file units, loaded back."""
    m = load_mesh(mesh_file)
    model = EditModel(m)
    model.click(H)
    model.set_mode("anchor")
    model.click(A)
    pivot = m.V[40]
    model.set_rotation(0, [0.0, 0.0, 0.7], radius=0.3, pivot=pivot)
    h = model.picks.handles[0]
    assert h.rotation == (0.0, 0.0, 0.7) and h.radius == 0.3 and np.allclose(h.pivot, pivot)
    with pytest.raises(EditError, match="about z only"):  # the grid is 2D
        model.set_rotation(0, [0.5, 0.0, 0.0], radius=0.3)
    with pytest.raises(EditError, match="radius > 0"):
        model.set_rotation(0, [0.0, 0.0, 0.5], radius=0.0)
    assert model.picks.handles[0].rotation == (0.0, 0.0, 0.7)  # a refused change leaves the picks
    data = json.loads(model.save(tmp_path / "edit.json").read_text())["handles"][0]
    assert data["rotation"] == [0.0, 0.0, 0.7]
    assert data["radius"] == pytest.approx(0.3 / m.normalization.scale)
    assert np.allclose(data["pivot"], m.normalization.to_input(pivot))
    edit = read_edit_json(tmp_path / "edit.json", m)
    np.testing.assert_allclose(edit.handle_pivots, [pivot], atol=1e-12)
    np.testing.assert_allclose(edit.handle_radii, [0.3], atol=1e-12)
    back = EditModel(m, edit).picks.handles[0]
    assert back.rotation == h.rotation and np.allclose(back.pivot, h.pivot) and back.radius == pytest.approx(0.3)
    model.set_target(0, m.V[H] + [0.0, 0.1, 0.0])  # moving the target keeps the rotation
    assert model.picks.handles[0].rotation == (0.0, 0.0, 0.7)
    model.undo()
    model.undo()
    assert model.picks.handles[0].rotation == (0.0, 0.0, 0.0) and model.picks.handles[0].pivot is None


def test_a_click_picks_the_nearest_corner_of_the_face_it_hits():
    m = grid_mesh(8)
    h = 1.0 / 8  # the grid's spacing (normalised units)
    p = m.V[H] + [0.3 * h, -0.2 * h, 0.0]  # inside a face next to vertex H
    vertex, point = ray_pick(m.V, m.F, p + [0.0, 0.0, 2.0], [0.0, 0.0, -1.0])
    assert vertex == H and np.allclose(point, p)
    assert ray_pick(m.V, m.F, [3.0, 3.0, 2.0], [0.0, 0.0, -1.0]) is None  # beside the mesh
    assert ray_pick(m.V, m.F, p + [0.0, 0.0, 2.0], [0.0, 0.0, 1.0]) is None  # looking away
    # two sheets: a coarse front one and a fine back one just behind it; the click picks on the front
    # sheet although a back vertex lies nearer the hit point
    front = Mesh(np.array([[-1.0, -1, 0.1], [1, -1, 0.1], [0, 1, 0.1]]), np.array([[0, 1, 2]]))
    back = grid_mesh(4)
    V = np.concatenate([front.V, back.V])
    F = np.concatenate([front.F, back.F + 3])
    vertex, _ = ray_pick(V, F, [0.0, 0.0, 5.0], [0.0, 0.0, -1.0])
    assert vertex < 3
    faces, t = ray_triangle_hits(V, F, [0.0, 0.0, 5.0], [0.0, 0.0, -1.0])
    assert faces[0] == 0 and np.all(np.diff(t) >= 0) and np.isclose(t[0], 4.9)


def test_settings_are_deform_configs_fields_with_their_docstrings():
    settings = {s.name: s for s in panel_settings()}
    docs = field_docs(DeformConfig)
    for name, s in settings.items():
        assert s.hint.startswith(docs[name])
    assert settings["prior"].choices == PRIORS and settings["prior"].default == DeformConfig.prior
    assert "Empty: the preset, 300" in settings["iters_first"].hint  # from apap_mi.presets, not restated
    values = {"prior": "none", "iters_first": " 25 ", "iters_second": "", "seed": 3, "device": "", "lora": True}
    assert parse_settings(values) == {"prior": "none", "iters_first": 25, "seed": 3}
    with pytest.raises(ConfigError, match="iters_first must be a whole number or empty"):
        parse_settings({"iters_first": "many"})
    with pytest.raises(ConfigError, match="--iters-first must be 0 or more"):
        parse_settings({"iters_first": "-2"})


def test_mesh_glb_keeps_texture_seams_and_updates_positions():
    from apap_mi.editor.display import MeshGLB

    m = grid_mesh(4)
    # a seam: the faces of the left half use their own copy of the texture coordinates
    FTC = m.FTC.copy()
    left = m.V[m.F].mean(axis=1)[:, 0] < 0
    FTC[left] += len(m.TC)
    seamed = normalize(Mesh(m.V, m.F, TC=np.concatenate([m.TC, m.TC]), FTC=FTC, texture=m.texture))
    glb = MeshGLB(seamed)
    assert len(glb.corner_vertex) > len(m.V)  # the seam's vertices are split in the GLB...
    np.testing.assert_array_equal(glb.corner_vertex[glb.faces], seamed.F)  # ...and show the same triangles
    data = glb.glb(seamed.V + [0.0, 1.0, 0.0])
    assert data[:4] == b"glTF" and int.from_bytes(data[8:12], "little") == len(data)
    doc = _glb_json(data)
    assert doc["accessors"][1]["min"][1] == pytest.approx(seamed.V[:, 1].min() + 1.0, abs=1e-6)
    assert "KHR_materials_unlit" in doc["extensionsUsed"] and doc["images"][0]["mimeType"] == "image/png"
    plain = MeshGLB(normalize(Mesh(m.V, m.F)))  # neither texture nor colours: lit, so its shape shows
    assert not plain.unlit and "extensionsUsed" not in _glb_json(plain.glb())


def _glb_json(data: bytes) -> dict:
    n = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + n])


# ----------------------------------------------------------------------------------------------
# The server, driven through viser's Python API


@pytest.fixture
def app(mesh_file, tmp_path):
    from apap_mi.editor.app import EditorApp

    app = EditorApp(mesh_file, out=tmp_path / "editor", port=0,
                    overrides={"picture_resolution": 32, "frame_every": 0, "spp": 1})
    yield app
    app.stop()


def click_vertex(app, v: int, layer: str = "source") -> str:
    """A click straight down onto vertex ``v`` of a planar mesh (as the browser sends it: a ray)."""
    P = app.layers[layer].V[v] + app.layers[layer].offset
    return app.click(layer, P + [0.0, 0.0, 3.0], [0.0, 0.0, -1.0])


def make_edit(app, dy: float = 0.12) -> None:
    click_vertex(app, H)
    app.model.set_target(0, app.mesh.V[H] + [0.0, dy, 0.0])
    app.mode.value = "anchor"
    click_vertex(app, A)


def test_server_serves_the_page_and_clicks_become_picks(app):
    html = urllib.request.urlopen(app.url, timeout=10).read()
    assert b"<!doctype html>" in html[:200].lower() and app.url.startswith("http://127.0.0.1:")
    assert "source" in app.layers and app.layers["source"].node.glb_data[:4] == b"glTF"
    make_edit(app)
    assert [h.vertex for h in app.model.picks.handles] == [H] and app.model.picks.anchors == (A,)
    assert len(app._markers) == 2 and "1 handles, 1 anchors" in app.info.content
    app.press("Undo")
    assert app.model.picks.anchors == () and len(app._markers) == 1
    app.press("Redo")
    app.press("save")
    saved = read_edit_json(app.out / "edit.json", app.mesh)
    assert saved.handle_ids.tolist() == [H] and "Saved" in app.last_message


RUNS = {
    "L_h only": ({"prior": "none", "iters_first": "40"}, {}, ["--prior", "none", "--iters-first", "40"]),
    # the grid is named as a category the prior knows, so its SecondStage runs (it skips unknown objects), and
    # the gate is off (a grid is no table, so the gate's reading of it means nothing)
    "embedded prior": ({"prior": "tiny", "iters_first": "3", "iters_second": "3", "lora": False},
                       {"resolution": 32, "deterministic": True, "object_name": "table", "min_prior_gap": 0.0},
                       ["--prior", "tiny", "--iters-first", "3", "--iters-second", "3", "--no-lora", "--resolution", "32",
                        "--deterministic", "--object", "table", "--min-prior-gap", "0"]),
}


@pytest.mark.parametrize("name", RUNS)
def test_a_run_in_the_editor_is_the_command_line_run(app, mesh_file, tmp_path, name):
    """Run APAP with the panel's settings: live previews arrive, the run folder is deform's, and
    `apap-mi deform --edit` with the same edit and settings writes the same mesh."""
    panel, overrides, flags = RUNS[name]
    app.overrides.update(overrides)
    make_edit(app)
    for field, value in panel.items():
        app.inputs[field].value = value
    app.press("run")
    assert app.buttons["stop"].disabled is False and app.buttons["run"].disabled is True
    app.worker.join(120)
    assert not app.last_error, app.last_message
    assert "done: handle error" in app.last_message and app.progress.value == 100.0
    run = app.out / "apap"
    assert app.previews["apap"] >= 2 and app.show.value == "APAP"  # live, then the final result
    written = app.mesh.normalization.to_unit(load_mesh(run / "deformed.obj", normalise=False).V)
    np.testing.assert_allclose(app.layers["apap"].V, written, atol=1e-7)  # the view shows the final result
    report = json.loads((run / "report.json").read_text())
    first, second = int(panel["iters_first"]), int(panel.get("iters_second", 0))
    assert report["iterations"] == {"first": first, "second": second}
    assert {"edit.json", "command.json", "state.pt", "summary.png"} <= {p.name for p in run.iterdir()}
    ref = tmp_path / "cli"
    assert cli(["deform", str(mesh_file), "--edit", str(run / "edit.json"), "--out", str(ref), *flags,
                "--picture-resolution", "32", "--frame-every", "0", "--spp", "1"]) == 0
    assert (ref / "deformed.obj").read_bytes() == (run / "deformed.obj").read_bytes()
    wait_until(lambda: not app.buttons["run"].disabled, 10, "Run to be enabled again")


def test_stop_leaves_a_run_that_resume_finishes(app):
    """Stop, Resume in the editor, Stop again: `apap-mi deform --resume` finishes from the folder alone."""
    make_edit(app)
    app.inputs["prior"].value = "none"
    app.inputs["iters_first"].value = "3000"  # long enough that Stop, pressed at the first live preview, lands in time
    run = app.out / "apap"
    for start in ("run", "resume"):
        previews = app.previews["apap"]
        app.press(start)
        wait_until(lambda: app.previews["apap"] > previews, 30, "a live preview")
        app.press("stop")
        app.worker.join(30)
        assert "stopped" in app.last_message and not app.last_error, app.last_message
        assert (run / "state.pt").is_file() and not (run / "report.json").exists()
        wait_until(lambda: not app.buttons["resume"].disabled, 10, "Resume to be enabled")
    assert cli(["deform", "--resume", str(run)]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["iterations"]["first"] == 3000


def test_arap_and_lh_only_appear_beside_the_result(app):
    make_edit(app, dy=0.2)
    app.press("ARAP")
    wait_until(lambda: app.previews["arap"] > 0, 20, "the ARAP layer")  # shown before its pictures are written
    app.worker.join(60)
    assert not app.last_error, app.last_message
    assert (app.out / "arap" / "report.json").is_file()
    assert np.linalg.norm(app.layers["arap"].V[H] - app.model.picks.handles[0].target) < 1e-3
    app.inputs["iters_first"].value = "30"
    app.press("L_h only")
    app.worker.join(60)
    assert not app.last_error, app.last_message
    assert json.loads((app.out / "lh_only" / "report.json").read_text())["method"] == "L_h only"
    assert app.show.options == ("source", "L_h only", "ARAP", "side by side")
    app.show.value = "side by side"
    offsets = [app.layers[k].offset[0] for k in ("source", "lh", "arap")]
    assert offsets[0] == 0 and offsets[1] > 1 and offsets[2] > offsets[1]
    assert all(app.layers[k].node.visible for k in app.layers)
    assert "added anchor" in click_vertex(app, A + 1, layer="lh")  # picks work on every layer
    app.show.value = "ARAP"
    assert [app.layers[k].node.visible for k in ("source", "lh", "arap")] == [False, False, True]


def test_bad_input_is_shown_in_the_panel_and_the_server_goes_on(app, tmp_path):
    app.press("run")  # no picks yet
    assert app.last_error and "no handles" in app.last_message
    make_edit(app)
    app.inputs["iters_first"].value = "lots"
    app.press("run")
    assert app.last_error and "iters_first must be a whole number" in app.last_message
    app.inputs["iters_first"].value = ""
    app.inputs["prior"].value = "sd"
    app.inputs["model"].value = str(tmp_path / "no-such-model")
    app.press("run")  # fails in the worker, while loading the model
    app.worker.join(60)
    assert app.last_error and "no-such-model" in app.last_message
    bad = tmp_path / "broken.obj"
    bad.write_text("v 0 0 0\nf 1 2 3\n")
    app.mesh_field.value = str(bad)
    app.press("load mesh")
    assert app.last_error and "broken.obj" in app.last_message
    app.edit_field.value = str(tmp_path / "missing.json")
    app.press("load edit")
    assert app.last_error and "edit file not found" in app.last_message
    assert app.model.picks.anchors == (A,)  # nothing was lost
    assert urllib.request.urlopen(app.url, timeout=10).status == 200


def test_command_line_settings_start_the_panel(mesh_file, tmp_path):
    from apap_mi.editor.app import EditorApp
    from apap_mi.options import DEFAULT_PRIOR

    app = EditorApp(mesh_file, out=tmp_path / "ed", port=0,
                    overrides={"prior": "none", "iters_first": 12, "picture_resolution": 32})
    try:
        assert app.inputs["prior"].value == "none" and app.inputs["iters_first"].value == "12"
        assert app.panel_overrides() == {"prior": "none", "iters_first": 12, "picture_resolution": 32}
        app.inputs["prior"].value = DEFAULT_PRIOR  # back to the default: the panel, not the flag, decides
        assert app.panel_overrides() == {"iters_first": 12, "picture_resolution": 32}
    finally:
        app.stop()


# ----------------------------------------------------------------------------------------------
# The command


def test_edit_help_loads_no_viser_or_torch():
    code = ("import sys\nfrom apap_mi.cli import build_parser\n"
            "try:\n    build_parser().parse_args(['edit', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('torch', 'viser', 'drjit', 'mitsuba') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "usage: apap-mi edit" in out and "--port" in out
    assert out.strip().splitlines()[-1] == "HEAVY []", out[-2000:]


def _sigint_as_in_a_terminal() -> None:
    """A test run started in the background of a shell (``make test &``) has SIGINT ignored, and a child
    inherits that: Python then installs no KeyboardInterrupt handler. A terminal's Ctrl-C finds SIG_DFL."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "kill"])
def test_edit_command_serves_until_ctrl_c(mesh_file, tmp_path, stop):
    # The output is read on a thread all along, so a full pipe cannot block the editor; if it does not stop,
    # SIGABRT makes faulthandler print every thread's stack into that output, which the failure shows.
    env = dict(os.environ, PYTHONFAULTHANDLER="1")
    proc = subprocess.Popen([sys.executable, "-m", "apap_mi.cli", "edit", str(mesh_file), "--port", "0",
                             "--out", str(tmp_path / "ed")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, preexec_fn=_sigint_as_in_a_terminal if stop == signal.SIGINT else None)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        end = time.time() + 60
        while time.time() < end and proc.poll() is None and not any(l.startswith("[apap-mi] editor at") for l in lines):
            time.sleep(0.2)
        assert any(l.startswith("[apap-mi] editor at http://127.0.0.1:") for l in lines), "".join(lines)
        url = next(l for l in lines if l.startswith("[apap-mi] editor at")).split()[3]
        assert urllib.request.urlopen(url, timeout=10).status == 200
        proc.send_signal(stop)
        try:
            code = proc.wait(90)  # a loaded machine (a parallel test run) can take tens of seconds to shut down
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            proc.wait(30)
            reader.join(10)
            pytest.fail(f"the editor did not stop within 90 s of {stop.name}; its output and stacks:\n" + "".join(lines))
        reader.join(10)
        assert code == 0, "".join(lines)
        assert "[apap-mi] editor stopped" in "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert cli(["edit", str(tmp_path / "nothing.obj")]) == 2  # a missing mesh: one line, no server


def test_progress_total_leaves_out_a_second_stage_the_preset_skips():
    """The panel's iteration count follows what deform will run: a 3D mesh with the embedded prior gets
    no SecondStage iterations (its preset skips them) unless asked for; a 2D mesh and --stages second keep them."""
    from apap_mi.edit import Edit
    from apap_mi.editor.jobs import iterations_of
    from conftest import sphere_mesh

    sphere, grid = sphere_mesh(1), grid_mesh(4)
    for m in (sphere, grid):
        e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [len(m.V) - 1], m.V[[-1]])
        c = DeformConfig(prior="tiny", object_name="table")
        expected = (300, 0) if m is sphere else (300, 700)
        assert iterations_of(c, m, e) == expected
        assert iterations_of(dataclasses.replace(c, skip_second_stage=False), m, e)[1] == (1000 if m is sphere else 700)
        assert iterations_of(dataclasses.replace(c, stages="second"), m, e) == (0, 1000 if m is sphere else 700)


def test_progress_total_leaves_out_the_second_stage_of_an_object_the_prior_does_not_know():
    """An object the embedded prior has no category for: deform skips its SecondStage (skip_unknown), and the
    panel's total says so before any model is loaded; --no-skip-unknown and a known name keep it. The real
    run agrees (no SecondStage iteration)."""
    from apap_mi.deform import deform
    from apap_mi.edit import Edit
    from apap_mi.editor.jobs import iterations_of

    m = grid_mesh(4)
    e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [len(m.V) - 1], m.V[[-1]])
    horse = DeformConfig(prior="tiny", object_name="horse")
    assert iterations_of(horse, m, e) == (300, 0)
    assert iterations_of(dataclasses.replace(horse, skip_unknown=False), m, e) == (300, 700)
    assert iterations_of(dataclasses.replace(horse, object_name="dining tables"), m, e) == (300, 700)
    small = dataclasses.replace(horse, iters_first=3, iters_second=2, resolution=32, spp=1, frame_every=0)
    with pytest.warns(UserWarning, match="no model of 'horse'"):
        r = deform(m, e, small, progress=False)
    assert iterations_of(small, m, e) == (3, 0) and r.history["stage"].count(2) == 0
