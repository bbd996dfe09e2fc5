"""Small meshes generated in code, shared by the tests."""

from __future__ import annotations

import functools
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

import apap_mi  # noqa: F401  (sets DRJIT_LIBLLVM_PATH before anything imports drjit)
from apap_mi.geometry import Mesh, normalize


def grid_mesh(n: int = 8, jitter: float = 0.0, seed: int = 0) -> Mesh:
    """A planar (z = 0) triangulated square with n x n quads, normalised, with UVs and a texture."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1), indexing="xy")
    V = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)
    if jitter:
        inner = (V[:, 0] > 0) & (V[:, 0] < 1) & (V[:, 1] > 0) & (V[:, 1] < 1)
        V[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) / n
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    tex = np.zeros((16, 16, 3), np.float32)
    tex[..., 0] = np.linspace(0, 1, 16)[None, :]
    tex[..., 1] = np.linspace(1, 0, 16)[:, None]
    return normalize(Mesh(V, F, TC=V[:, :2].copy(), FTC=F.copy(), texture=tex, name="grid"))


def sphere_mesh(subdivisions: int = 2) -> Mesh:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = np.asarray(m.vertices) * np.array([1.0, 0.8, 0.6])  # not too symmetric
    return normalize(Mesh(V, np.asarray(m.faces), name="ellipsoid"))


@pytest.fixture
def grid():
    return grid_mesh(8, jitter=0.3)


@pytest.fixture
def sphere():
    return sphere_mesh(2)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module's tests: tiny models gain nothing from threads, and one thread avoids
    oversubscribing a shared CPU (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@functools.lru_cache(maxsize=1)
def sample_lh_only():
    """The shipped sample (apap-mi demo's table), its edit and its L_h-only result under the default prior: the
    negative control of the SecondStage's structure terms, computed once per session."""
    from apap_mi.commands.demo import sample_dir
    from apap_mi.deform import DeformConfig, deform
    from apap_mi.edit import read_edit_json
    from apap_mi.geometry import load_mesh

    mesh = load_mesh(sample_dir() / "mesh.obj")
    edit = read_edit_json(sample_dir() / "edit.json", mesh)
    return mesh, edit, deform(mesh, edit, DeformConfig(stages="first"), progress=False)
