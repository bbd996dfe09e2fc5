"""What a run's pictures and report show: the pictures' look and the name of the method that ran."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from apap_mi import outputs
from apap_mi.deform import DeformConfig, deform
from apap_mi.edit import Edit
from apap_mi.geometry import Mesh
from apap_mi.outputs import method_name, picture_look
from apap_mi.render import Renderer
from conftest import grid_mesh, sphere_mesh

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 weights


@pytest.mark.parametrize(
    ("stages", "prior", "init", "expected"),
    [
        ("both", "tiny", "lh", "APAP"),  # Alg. 1: not "L_h only" although a FirstStage ran
        ("both", "sd", "lh", "APAP"),
        ("first", "tiny", "lh", "L_h only"),
        ("both", "none", "lh", "L_h only"),  # no prior: the SecondStage is skipped
        ("second", "none", "lh", "L_h only"),  # ... and the FirstStage runs instead
        ("second", "tiny", "lh", "APAP (SecondStage only)"),
        ("second", "tiny", "arap", "APAP (SecondStage only)"),  # starts from J_0 whatever init says
        ("both", "tiny", "arap", "APAP (ARAP init)"),
        ("first", "sd", "poisson", "Poisson init"),
    ],
)
def test_method_name_says_which_stages_ran(stages, prior, init, expected):
    m = sphere_mesh(1)
    e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [30], m.V[[30]])
    assert method_name(DeformConfig(stages=stages, prior=prior, init=init).resolved(m, e)) == expected


def test_picture_look_shades_only_plain_3d_meshes():
    plain = sphere_mesh(1)
    coloured = Mesh(plain.V, plain.F, colors=np.tile([0.8, 0.3, 0.2], (len(plain.V), 1)))
    tex = np.full((4, 4, 3), 0.5, np.float32)
    textured = Mesh(plain.V, plain.F, TC=plain.V[:, :2] * 0.5 + 0.5, FTC=plain.F.copy(), texture=tex)
    assert picture_look(plain, "unlit", "3d") == "shaded"
    assert picture_look(plain, "shaded", "3d") == "shaded"
    assert picture_look(coloured, "unlit", "3d") == "unlit"
    assert picture_look(textured, "unlit", "3d") == "unlit"
    assert picture_look(grid_mesh(4), "unlit", "2d") == "unlit"  # textured, planar
    assert picture_look(Mesh(grid_mesh(4).V, grid_mesh(4).F), "unlit", "2d") == "unlit"  # plain, planar


def _object_luminance_std(renderer, V: np.ndarray) -> float:
    """Std of the luminance over the pixels fully covered by the mesh in view 0."""
    with torch.no_grad():
        rgb, mask = renderer(torch.as_tensor(V, dtype=torch.float32), view=0, seed=0, background=(1.0, 1.0, 1.0))
    inside = mask.numpy() > 0.999
    assert inside.sum() > 100  # the mesh fills a good part of the frame
    return float((rgb.numpy() @ LUMINANCE)[inside].std())


def test_pictures_of_a_plain_3d_mesh_are_shaded_and_labelled(tmp_path, monkeypatch):
    """An L_h-only run on a mesh without texture or colours: the summary's renderer is shaded, its
    object pixels vary (unlit they are one flat grey), and the report names the method."""
    m = sphere_mesh(1)
    e = Edit([0], m.V[[0]] + [0.0, 0.1, 0.0], [30, 5, 20], m.V[[30, 5, 20]])
    seen = {}
    real = outputs.write_all

    def recording(out, source, edit, result, renderer, *args, **kwargs):
        seen["pictures"] = renderer
        return real(out, source, edit, result, renderer, *args, **kwargs)

    monkeypatch.setattr(outputs, "write_all", recording)
    deform(m, e, DeformConfig(prior="none", iters_first=2, resolution=32, picture_resolution=32, frame_every=0),
           out_dir=tmp_path, progress=False)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["method"] == "L_h only" and report["config"]["look"] == "unlit"
    assert (tmp_path / "summary.png").is_file()

    pictures = seen["pictures"]
    assert pictures.look == "shaded" and pictures.num_views == 4
    unlit = Renderer(m, "3d", resolution=32, spp=4, look="unlit")  # negative control: what the pictures were
    shaded_std = _object_luminance_std(pictures, m.V)
    unlit_std = _object_luminance_std(unlit, m.V)
    assert unlit_std < 1e-4 < 0.03 < shaded_std, (unlit_std, shaded_std)
