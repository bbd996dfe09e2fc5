"""Bad input through the command line, as a user types it: one `apap-mi: error:` line, exit 2, nothing written.

Each case builds its inputs in a fresh folder, runs the installed `apap-mi` script in a subprocess and
checks: exit status 2; stderr is exactly one line that starts with ``apap-mi: error:`` and names the
problem (a regular expression per case); no ``Traceback``; no ``report.json``/``deformed.obj`` under the
output folder; every input file byte-identical afterwards.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

APAP_MI = str(Path(sys.executable).with_name("apap-mi"))


def _grid_obj(n: int = 4, offset=(0.0, 0.0), start: int = 1) -> tuple[list[str], list[str]]:
    """OBJ 'v' and 'f' lines of a planar n x n-quad grid on [0, 1]^2 + offset (indices from ``start``)."""
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="xy")
    verts = [f"v {x + offset[0]:.6f} {y + offset[1]:.6f} 0" for x, y in zip(u.ravel(), v.ravel())]
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + start
    faces = []
    for a, b, c, d in zip(idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()):
        faces += [f"f {a} {b} {d}", f"f {a} {d} {c}"]
    return verts, faces


def _write(path: Path, text: str | bytes) -> Path:
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _edit(handle=(1.0, 1.0, 0.0), target=(1.0, 1.3, 0.0), anchors=((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))) -> str:
    return json.dumps({"handles": [{"position": list(handle), "target": list(target)}],
                       "anchors": [{"position": list(a)} for a in anchors]})


def _setup(d: Path) -> dict[str, Path]:
    """The good inputs every case starts from: a 2D grid mesh, an edit, APAP-Bench keypoint files."""
    v, f = _grid_obj()
    files = {
        "mesh": _write(d / "grid.obj", "\n".join(v + f) + "\n"),
        "edit": _write(d / "edit.json", _edit()),
        "handles": _write(d / "handles.txt", "24 1.0 1.3 0.0\n"),
        "anchors": _write(d / "anchors.txt", "0 0.0 0.0 0.0\n4 1.0 0.0 0.0\n"),
    }
    v1, f1 = _grid_obj(offset=(0.0, 0.0))
    v2, f2 = _grid_obj(offset=(3.0, 0.0), start=len(v1) + 1)
    files["two_pieces"] = _write(d / "two_pieces.obj", "\n".join(v1 + v2 + f1 + f2) + "\n")
    files["nan"] = _write(d / "nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    files["no_faces"] = _write(d / "no_faces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    files["garbage_ply"] = _write(d / "garbage.ply", bytes(np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8)))
    files["not_json"] = _write(d / "bad.json", "{handles: oops")
    files["no_target"] = _write(d / "no_target.json", json.dumps({"handles": [{"position": [1, 1, 0]}], "anchors": []}))
    files["range_handles"] = _write(d / "range.txt", "999 1.0 1.3 0.0\n")
    files["same_anchor"] = _write(d / "same.txt", "24 1.0 1.0 0.0\n")
    files["twice"] = _write(d / "twice.txt", "24 1.0 1.3 0.0\n24 1.0 1.4 0.0\n")
    files["a_file"] = _write(d / "a_file.txt", "I am a file\n")
    for name, fields in ROTATION_FIELDS.items():
        data = json.loads(_edit())
        data["handles"][0].update(fields)
        files[name] = _write(d / f"{name}.json", json.dumps(data))
    (d / "not_a_run").mkdir()
    files.update(_lora_folders(d))
    return files


def _lora_folders(d: Path) -> dict[str, Path]:
    """LoRA folders that --lora-dir must refuse: no weights, bad metadata.json, damaged weights, and an
    adapter in the official layout for a Stable Diffusion UNet (the default prior is the embedded one)."""
    import torch

    folders = {name: d / name for name in ("lora_empty", "lora_bad_meta", "lora_garbage", "lora_sd")}
    for folder in folders.values():
        folder.mkdir()
    _write(folders["lora_empty"] / "notes.txt", "no weights here\n")
    _write(folders["lora_bad_meta"] / "pytorch_lora_weights.bin", b"")
    _write(folders["lora_bad_meta"] / "metadata.json", "{object_name: oops")
    _write(folders["lora_garbage"] / "pytorch_lora_weights.bin", bytes(range(256)) * 4)
    key = "down_blocks.0.attentions.0.transformer_blocks.0.attn1.processor.to_q_lora"
    torch.save({f"unet.{key}.down.weight": torch.zeros(4, 320), f"unet.{key}.up.weight": torch.zeros(320, 4)},
               folders["lora_sd"] / "pytorch_lora_weights.bin")
    _write(folders["lora_sd"] / "metadata.json", json.dumps({"object_name": "fox_doll", "special_token": "sks"}))
    return folders


ROTATION_FIELDS = {
    "rot_quaternion": {"rotation": [0, 0, 0.38, 0.92], "radius": 0.5},
    "rot_degrees": {"rotation": [0, 0, 90], "radius": 0.5},
    "rot_no_radius": {"rotation": [0, 0, 1.0]},
    "rot_radius_0": {"rotation": [0, 0, 1.0], "radius": 0},
    "rot_about_x": {"rotation": [1.0, 0, 0], "radius": 0.5},
    "rot_far_pivot": {"rotation": [0, 0, 1.0], "radius": 0.5, "pivot": [5.0, 5.0, 0.0]},
    "rot_radius_alone": {"radius": 0.5},
}
"""Bad rotation fields of the edit's handle (the grid is 2D, its file units the unit square)."""

# (case id, argv with {name} placeholders for the files of _setup, extra environment, what stderr must name)
CASES = [
    ("missing mesh", ["deform", "{d}/no_such.obj", "--edit", "{edit}", "--out", "{out}"], {}, r"mesh file not found"),
    ("mesh is a folder", ["deform", "{d}", "--edit", "{edit}", "--out", "{out}"], {}, r"is a folder"),
    ("unsupported format", ["deform", "{a_file}", "--edit", "{edit}", "--out", "{out}"], {}, r"unsupported format"),
    ("mesh without faces", ["deform", "{no_faces}", "--edit", "{edit}", "--out", "{out}"], {}, r"no faces"),
    ("garbage PLY", ["deform", "{garbage_ply}", "--edit", "{edit}", "--out", "{out}"], {}, r"garbage\.ply"),
    ("NaN vertex", ["deform", "{nan}", "--edit", "{edit}", "--out", "{out}"], {}, r"NaN"),
    ("floating component", ["deform", "{two_pieces}", "--edit", "{edit}", "--out", "{out}"], {}, r"(?i)component"),
    ("missing edit", ["deform", "{mesh}", "--edit", "{d}/nope.json", "--out", "{out}"], {}, r"edit file not found"),
    ("edit not JSON", ["deform", "{mesh}", "--edit", "{not_json}", "--out", "{out}"], {}, r"not valid JSON"),
    ("handle without target", ["deform", "{mesh}", "--edit", "{no_target}", "--out", "{out}"], {}, r"target"),
    ("index out of range", ["deform", "{mesh}", "--handles", "{range_handles}", "--anchors", "{anchors}", "--out", "{out}"],
     {}, r"out of range"),
    ("handle is an anchor", ["deform", "{mesh}", "--handles", "{handles}", "--anchors", "{same_anchor}", "--out", "{out}"],
     {}, r"both a handle and an anchor"),
    ("duplicate handle index", ["deform", "{mesh}", "--handles", "{twice}", "--anchors", "{anchors}", "--out", "{out}"],
     {}, r"listed twice"),
    ("no edit given", ["deform", "{mesh}", "--out", "{out}"], {}, r"--edit"),
    ("rotation as a quaternion", ["deform", "{mesh}", "--edit", "{rot_quaternion}", "--init", "transforms", "--out", "{out}"],
     {}, r"handles\[0\]: 'rotation' must be a list of three numbers \(axis-angle"),
    ("rotation in degrees", ["deform", "{mesh}", "--edit", "{rot_degrees}", "--init", "transforms", "--out", "{out}"],
     {}, r"'rotation' .* radians \(90° is 1\.5708\)"),
    ("rotation without radius", ["deform", "{mesh}", "--edit", "{rot_no_radius}", "--out", "{out}"], {}, r"needs a 'radius'"),
    ("radius 0", ["deform", "{mesh}", "--edit", "{rot_radius_0}", "--out", "{out}"], {}, r"'radius' must be a number > 0"),
    ("2D rotation about x", ["deform", "{mesh}", "--edit", "{rot_about_x}", "--out", "{out}"], {}, r"2D .* about z only"),
    ("pivot outside the mesh", ["deform", "{mesh}", "--edit", "{rot_far_pivot}", "--out", "{out}"], {}, r"'pivot' .* outside"),
    ("radius without rotation", ["arap", "{mesh}", "--edit", "{rot_radius_alone}", "--out", "{out}"], {},
     r"'radius' without 'rotation'"),
    ("unknown init", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--init", "rotations"], {}, r"invalid choice"),
    ("negative iterations", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--iters-first", "-5"], {},
     r"--iters-first must be 0 or more"),
    ("resolution 0", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--resolution", "0"], {},
     r"--resolution must be at least 1"),
    ("negative lr", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--lr", "-1"], {}, r"--lr must be a positive"),
    ("t_max above 1", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--sds-t-max", "2"], {}, r"sds-t-max"),
    ("t_max_end above 1", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--sds-t-max-end", "1.5"], {},
     r"--sds-t-max-end must lie in \[0, 1\]"),
    ("t_max_end above t_max", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--sds-t-max-end", "0.8"], {},
     r"schedule only lowers t_max"),
    ("unknown update rule", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--optimizer-second", "sgd"], {},
     r"invalid choice: 'sgd'"),
    ("negative gate", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--min-prior-gap", "-0.1"], {},
     r"--min-prior-gap must be a finite number >= 0"),
    ("negative guidance", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--sds-guidance-scale", "-1"], {},
     r"--sds-guidance-scale must be a finite number >= 0"),
    ("not an int", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--iters-first", "many"], {}, r"invalid int"),
    ("unknown prior", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--prior", "dalle"], {}, r"invalid choice"),
    ("--out is a file", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{a_file}"], {}, r"is a file"),
    ("--resume of no run", ["deform", "--resume", "{d}/not_a_run"], {}, r"not a run folder"),
    ("unknown preset", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--preset", "dreams"], {}, r"invalid choice"),
    ("missing --lora-dir", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--lora-dir", "{d}/no_lora"], {},
     r"LoRA folder not found"),
    ("--lora-dir without weights", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--lora-dir", "{lora_empty}"],
     {}, r"holds no pytorch_lora_weights"),
    ("--lora-dir bad metadata", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--lora-dir", "{lora_bad_meta}"],
     {}, r"metadata\.json is not valid JSON"),
    ("--lora-dir damaged weights", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--iters-first", "1",
                                    "--prior", "tiny", "--lora-dir", "{lora_garbage}"], {}, r"cannot be read as LoRA weights"),
    ("--lora-dir for another model", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--iters-first", "1",
                                      "--prior", "tiny", "--lora-dir", "{lora_sd}"], {}, r"does not fit prior 'tiny'"),
    ("--lora-dir with the exemplar prior", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--iters-first", "1",
                                            "--lora-dir", "{lora_sd}"], {}, r"prior 'exemplar' takes no adapters"),
    ("--lora-dir with --prior none", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--prior", "none",
                                      "--lora-dir", "{lora_sd}"], {}, r"--prior none has none"),
    ("--resume of nothing", ["deform", "--resume", "{d}/nowhere"], {}, r"no such folder"),
    ("missing SD model", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--prior", "sd", "--model", "{d}/no/such/dir"],
     {}, r"(?i)stable diffusion model"),
    ("no libLLVM", ["deform", "{mesh}", "--edit", "{edit}", "--out", "{out}", "--stages", "first", "--iters-first", "1"],
     {"DRJIT_LIBLLVM_PATH": "{d}/libLLVM-missing.so"}, r"libLLVM"),
    ("arap: --out is a file", ["arap", "{mesh}", "--edit", "{edit}", "--out", "{a_file}"], {}, r"is a file"),
    ("arap: floating component", ["arap", "{two_pieces}", "--edit", "{edit}", "--out", "{out}"], {}, r"(?i)component"),
    ("render to a .jpg", ["render", "{mesh}", "--out", "{d}/x.jpg"], {}, r"\.png or \.exr"),
    ("arap: missing mesh", ["arap", "{d}/no_such.obj", "--edit", "{edit}", "--out", "{out}"], {}, r"mesh file not found"),
]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("argv, env, names", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(tmp_path, argv, env, names):
    import re

    d = tmp_path / "in"
    d.mkdir()
    files = _setup(d)
    out = tmp_path / "out"
    fill = {k: str(v) for k, v in files.items()} | {"d": str(d), "out": str(out)}
    before = _digest(d)
    environ = {**os.environ, **{k: v.format(**fill) for k, v in env.items()}}
    environ.pop("APAP_MI_DEBUG", None)
    run = subprocess.run([APAP_MI] + [a.format(**fill) for a in argv], capture_output=True, text=True,
                         env=environ, cwd=tmp_path, timeout=300)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    assert len(lines) == 1 and lines[0].startswith("apap-mi: error: "), run.stderr
    assert re.search(names, lines[0]), lines[0]
    written = [p for p in tmp_path.rglob("*") if p.name in ("report.json", "deformed.obj")]
    assert not written, written
    assert _digest(d) == before  # inputs untouched


def test_debug_shows_the_traceback(tmp_path):
    run = subprocess.run([APAP_MI, "deform", str(tmp_path / "no.obj"), "--edit", "e.json", "--out", str(tmp_path / "o"),
                          "--debug"], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "Traceback" in run.stderr and "InputFileError" in run.stderr
    env = {**os.environ, "APAP_MI_DEBUG": "1"}
    run = subprocess.run([APAP_MI, "arap", str(tmp_path / "no.obj"), "--edit", "e.json", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode != 0 and "Traceback" in run.stderr


def test_an_internal_bug_keeps_its_traceback():
    """Only UserError is turned into one line: any other exception is a bug and must show where it is."""
    code = ("import apap_mi.cli as c, argparse\n"
            "def boom(args): raise KeyError('bug')\n"
            "p = c.build_parser\n"
            "def build():\n"
            "    parser = p(); parser.set_defaults(func=boom); return parser\n"
            "c.build_parser = build\n"
            "c.main(['render', 'x.obj', '--out', 'x.png'])\n")
    # set_defaults on the top-level parser is overridden by the subcommand's own func: patch that instead
    code = code.replace("parser = p(); parser.set_defaults(func=boom); return parser",
                        "parser = p(); [s.set_defaults(func=boom) for a in parser._subparsers._group_actions "
                        "for s in a.choices.values()]; return parser")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1 and "Traceback" in run.stderr and "KeyError: 'bug'" in run.stderr
