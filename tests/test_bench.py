"""APAP-Bench layout reader, on a small tree in the official layout built here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from apap_mi.bench import BenchError, load_bench, read_data_list, read_object
from apap_mi.edit import read_keypoints
from apap_mi.geometry import load_mesh, save_obj
from conftest import grid_mesh


def write_object(obj_dir, object_name, edits, keypoints_dir="keypoints", n=3):
    """An object folder: mesh.obj (+ texture), metadata.json, and per edit {id: (handle, anchor)} indices."""
    mesh = grid_mesh(n)
    obj_dir.mkdir(parents=True)
    save_obj(mesh, obj_dir / "mesh.obj")
    (obj_dir / "metadata.json").write_text(json.dumps({"object_name": object_name, "category": "test"}))
    V = mesh.normalization.to_input(mesh.V)
    for eid, (h, a) in edits.items():
        d = obj_dir / keypoints_dir / eid
        d.mkdir(parents=True)
        (d / "user_single_keypoints.txt").write_text(f"{h} {V[h, 0] + 0.1} {V[h, 1]} {V[h, 2]}\n")
        (d / "constraint_single_keypoints.txt").write_text(f"{a} {V[a, 0]} {V[a, 1]} {V[a, 2]}\n")
    return mesh


@pytest.fixture
def bench(tmp_path):
    """apap_2d/processed/{a_cup_0000, a_cup_0001, a_hat_0000} and lora_ckpts/{a_cup_0000}."""
    root = tmp_path / "apap_2d"
    write_object(root / "processed" / "a_cup_0000", "cup", {"0024": (3, 5), "0000": (0, 5)})
    write_object(root / "processed" / "a_cup_0001", "cup", {"0008": (2, 6)}, keypoints_dir="keypoints_legacy")
    write_object(root / "processed" / "a_hat_0000", "hat", {})
    (root / "processed" / "a_cup_0000" / "keypoints" / "notes.txt").write_text("not an edit")
    lora = tmp_path / "lora_ckpts" / "a_cup_0000"
    lora.mkdir(parents=True)
    (lora / "metadata.json").write_text(json.dumps({"object_name": "cup", "special_token": "sks"}))
    return tmp_path


def test_reads_official_layout(bench):
    items = load_bench(bench / "apap_2d", lora_root=bench / "lora_ckpts")
    assert [it.name for it in items] == ["a_cup_0000", "a_cup_0001", "a_hat_0000"]
    assert [it.object_name for it in items] == ["cup", "cup", "hat"]
    cup = items[0]
    assert cup.mesh_path == bench / "apap_2d" / "processed" / "a_cup_0000" / "mesh.obj"
    assert [e.id for e in cup.edits] == ["0000", "0024"]
    eid, handles, anchors = cup.edits[1]
    assert handles == cup.mesh_path.parent / "keypoints" / "0024" / "user_single_keypoints.txt"
    assert anchors == cup.mesh_path.parent / "keypoints" / "0024" / "constraint_single_keypoints.txt"
    assert cup.lora_dir == bench / "lora_ckpts" / "a_cup_0000"
    assert [e.id for e in items[1].edits] == ["0008"] and items[1].lora_dir is None  # keypoints_legacy
    assert items[2].edits == []
    # the processed folder, or one object folder, are accepted as roots too
    assert [it.name for it in load_bench(bench / "apap_2d" / "processed")] == [it.name for it in items]
    assert load_bench(cup.mesh_path.parent)[0].edits == cup.edits


def test_paths_feed_the_edit_reader(bench):
    item = load_bench(bench / "apap_2d")[0]
    mesh = load_mesh(item.mesh_path)
    assert mesh.object_name == item.object_name and mesh.has_texture
    _, h, a = item.edits[1]
    edit = read_keypoints(h, a, mesh)
    assert edit.handle_ids.tolist() == [3] and edit.anchor_ids.tolist() == [5]
    assert np.allclose(edit.handle_displacement(mesh.V), [[0.1 * mesh.normalization.scale, 0, 0]])


def test_reads_official_data_list(bench):
    lines = [
        "# mesh, handles, anchors, lora",
        "apap_2d/processed/a_cup_0000/mesh.obj, apap_2d/processed/a_cup_0000/keypoints/0024/user_single_keypoints.txt, "
        "apap_2d/processed/a_cup_0000/keypoints/0024/constraint_single_keypoints.txt, lora_ckpts/a_cup_0000",
        "apap_2d/processed/a_cup_0001/mesh.obj, apap_2d/processed/a_cup_0001/keypoints_legacy/0008/user_single_keypoints.txt, "
        "apap_2d/processed/a_cup_0001/keypoints_legacy/0008/constraint_single_keypoints.txt, none",
        "",
        "apap_2d/processed/a_cup_0000/mesh.obj, apap_2d/processed/a_cup_0000/keypoints/0000/user_single_keypoints.txt, "
        "apap_2d/processed/a_cup_0000/keypoints/0000/constraint_single_keypoints.txt, lora_ckpts/a_cup_0000",
    ]
    (bench / "list.txt").write_text("\n".join(lines) + "\n")
    items = read_data_list(bench / "list.txt", base=bench)
    ref = {it.name: it for it in load_bench(bench / "apap_2d", lora_root=bench / "lora_ckpts")}
    assert [it.name for it in items] == ["a_cup_0000", "a_cup_0001"]
    assert [e.id for e in items[0].edits] == ["0024", "0000"]  # the list's order
    assert set(items[0].edits) == set(ref["a_cup_0000"].edits)
    assert items[0].lora_dir == ref["a_cup_0000"].lora_dir and items[1].lora_dir is None
    assert items[1].edits == ref["a_cup_0001"].edits and items[1].object_name == "cup"
    (bench / "bad.txt").write_text(lines[1].replace("0024/user", "0099/user") + "\n")
    with pytest.raises(BenchError, match=r"bad.txt:1: .*0099.* does not exist"):
        read_data_list(bench / "bad.txt", base=bench)


def test_layout_errors_name_the_fix(bench, tmp_path):
    obj = bench / "apap_2d" / "processed" / "a_hat_0000"
    (obj / "metadata.json").write_text(json.dumps({"category": "hat"}))
    with pytest.raises(BenchError, match="object_name"):
        read_object(obj)
    (obj / "metadata.json").unlink()
    with pytest.raises(BenchError, match="metadata.json is missing"):
        read_object(obj)
    cup = bench / "apap_2d" / "processed" / "a_cup_0000"
    (cup / "keypoints" / "0000" / "constraint_single_keypoints.txt").unlink()
    with pytest.raises(BenchError, match="lacks constraint_single_keypoints.txt"):
        read_object(cup)
    (bench / "lora_ckpts" / "a_cup_0000" / "metadata.json").unlink()
    (cup / "keypoints" / "0000" / "user_single_keypoints.txt").unlink()
    (cup / "keypoints" / "0000").rmdir()
    with pytest.raises(BenchError, match="has no metadata.json"):
        read_object(cup, lora_root=bench / "lora_ckpts")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BenchError, match="no <object>/mesh.obj"):
        load_bench(tmp_path / "empty")


def test_mesh2d_output_is_a_bench_object(tmp_path):
    from PIL import Image

    from test_mesh2d import run_mesh2d, star_rgba

    Image.fromarray(star_rgba()).save(tmp_path / "lobes.png")
    run_mesh2d([str(tmp_path / "lobes.png"), "--out", str(tmp_path / "bench" / "lobes_0000"), "--vertices", "300",
                "--suggest-edits", "2"])
    (item,) = load_bench(tmp_path / "bench")
    assert item.object_name == "lobes" and [e.id for e in item.edits] == ["0000", "0001"]
    mesh = load_mesh(item.mesh_path)
    for _, h, a in item.edits:
        read_keypoints(h, a, mesh)
