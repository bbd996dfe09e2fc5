"""Plausibility metrics: handle error, distance to the intended shape, distance to a family, k-NN GIQA.

- :func:`handle_error`: mean ||V[K_h] - T_h|| (normalised units), how well the edit was met.
- :func:`chamfer` (3D) and :func:`silhouette_iou_distance` (2D): distance to the intended shape
  build(θ') of an APAP-Synth edit.
- :func:`family_distance`: the same distance minimised over the family's parameters: is the result
  still a table at all, whatever table.
- :func:`knn_giqa`: the paper's k-NN GIQA (Gu et al. 2020), score = Σ over the k nearest reference
  features of 1/d with L1 distances d, k = 12; higher means closer to the reference renders. The
  feature extractor is pluggable (:func:`default_features` needs no download; :class:`TorchFeatures`
  wraps a user-supplied network such as InceptionV3's pool layer exported to TorchScript).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from apap_mi.geometry.mesh import Mesh
from apap_mi.synth.raster import Window, render, silhouette

GIQA_K = 12
"""k of the paper's k-NN GIQA."""


# ----------------------------------------------------------------------------------------------
# Handle error and distances between shapes


def handle_error(V: np.ndarray, handle_ids: np.ndarray, targets: np.ndarray) -> float:
    """Mean distance between the handles V[K_h] (H, 3) and their targets T_h (H, 3)."""
    V = np.asarray(V, dtype=np.float64)
    handle_ids = np.asarray(handle_ids, dtype=np.int64).reshape(-1)
    targets = np.asarray(targets, dtype=np.float64).reshape(len(handle_ids), -1)
    return float(np.linalg.norm(V[handle_ids, : targets.shape[1]] - targets, axis=1).mean())


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly distributed over the surface area, from ``default_rng(seed)``.

    The same seed on two meshes with the same faces gives points at the same barycentric
    coordinates of the same faces, so identical shapes yield identical samples.
    """
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    A = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    if A.sum() <= 0:
        raise ValueError("the mesh has zero surface area; nothing to sample")
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=n, p=A / A.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform in the triangle: (1 - s, s (1 - r2), s r2)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return np.einsum("nk,nkd->nd", w, V[F[f]])


def point_surface_distance(X: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(N,) distance from each point of ``X`` (N, 3) to the closest point of the surface (V, F)."""
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(X, dtype=np.float64), V, F)[0])


def chamfer(V_a: np.ndarray, F_a: np.ndarray, V_b: np.ndarray, F_b: np.ndarray, n: int = 10000, seed: int = 0) -> float:
    """Symmetric Chamfer distance between two surfaces, from ``n`` area-uniform samples of each.

    ½ (mean over samples a of A of d(a, B) + mean over samples b of B of d(b, A)), with d the
    distance to the other SURFACE (not to its samples), so there is no sampling floor: the value is 0
    (up to rounding) for the same shape however it is triangulated. Unsquared, in the meshes' units;
    samples use a fixed seed, so the value is reproducible.
    """
    V_a, F_a = np.asarray(V_a, dtype=np.float64), np.asarray(F_a, dtype=np.int64)
    V_b, F_b = np.asarray(V_b, dtype=np.float64), np.asarray(F_b, dtype=np.int64)
    X = sample_surface(V_a, F_a, n, seed)
    Y = sample_surface(V_b, F_b, n, seed + 1)
    return 0.5 * float(point_surface_distance(X, V_b, F_b).mean() + point_surface_distance(Y, V_a, F_a).mean())


def _vf(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, Mesh):
        return mesh.V, mesh.F
    V, F = mesh
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)


def silhouette_iou_distance(mesh_a, mesh_b, resolution: int = 1024) -> float:
    """1 - IoU of the orthographic xy silhouettes (the 2D rig's view) of two meshes in one frame.

    Args:
        mesh_a, mesh_b: :class:`Mesh` or (V, F) pairs, in the same units (e.g. a result and the
            intended target in the source's frame).
        resolution: pixels across the common square window around both. Thin parts need many: at
            256 pixels a table top is a few rows thick and one row more or less moves 1 - IoU by 0.1.
    """
    Va, Fa = _vf(mesh_a)
    Vb, Fb = _vf(mesh_b)
    window = Window.around(Va, Vb, margin=0.02)
    A = silhouette(Va, Fa, window, resolution)
    B = silhouette(Vb, Fb, window, resolution)
    union = np.logical_or(A, B).sum()
    return float(1.0 - np.logical_and(A, B).sum() / union) if union else 0.0


# ----------------------------------------------------------------------------------------------
# Distance to a family


def _unit(V: np.ndarray, planar: bool) -> np.ndarray:
    """Normalise points to their own unit cube (unit square in xy when ``planar``)."""
    dims = slice(0, 2) if planar else slice(0, 3)
    lo, hi = V[:, dims].min(axis=0), V[:, dims].max(axis=0)
    out = V.copy()
    out[:, dims] = (V[:, dims] - 0.5 * (lo + hi)) / float(np.max(hi - lo))
    return out


@dataclass(frozen=True)
class FamilyFitConfig:
    """How :func:`family_distance` searches the family."""

    n_candidates: int = 12
    """Family samples evaluated first (a coarse search); the best ones start the local searches."""
    starts: int = 3
    """Local searches (Nelder-Mead in the unit box of the shape parameters)."""
    max_evals: int | None = None
    """Evaluations per local search; None: 40 in 3D, 100 in 2D (2D members are cheaper to compare,
    and the thin parts of side views make their landscape rougher)."""
    n_samples: int = 1500
    """Surface samples per shape (3D)."""
    resolution: int = 1024
    """Resolution of the final silhouette comparison (2D)."""
    seed: int = 0
    """Seed of the surface samples and of the candidates (``seed * 1000 + k`` for candidate k)."""


@dataclass
class FamilyFit:
    """Result of :func:`family_distance`.

    Attributes:
        distance: the smallest distance found (Chamfer in 3D; in 2D, 1 - IoU of the silhouettes at the
            θ of smallest region Chamfer), both shapes normalised to their own unit cube.
        params: the family member that attains it.
        evaluations: how many shapes were built.
        seconds: wall time.
    """

    distance: float
    params: object
    evaluations: int
    seconds: float


def _front_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces of a closed mesh facing the camera on +z: their projections tile its silhouette."""
    n_z = (V[F[:, 1], 0] - V[F[:, 0], 0]) * (V[F[:, 2], 1] - V[F[:, 0], 1]) - (V[F[:, 1], 1] - V[F[:, 0], 1]) * (V[F[:, 2], 0] - V[F[:, 0], 0])
    return F[n_z > 1e-14]


def family_distance(mesh, category: str, init=None, config: FamilyFitConfig = FamilyFitConfig()) -> FamilyFit:
    """Distance from ``mesh`` to the closest member of a family, minimised over its shape parameters θ.

    Both shapes are normalised to their own unit cube (unit square for a planar mesh), so the question
    is only "is this still a <category>", not "is it the right size". A 3D mesh is compared by
    symmetric Chamfer distance with the family's members. A planar mesh is compared with their side
    views: the search minimises the Chamfer distance between the two REGIONS (area samples of the
    2D mesh against the projected front faces of the member, and back), which varies smoothly with θ
    where 1 - IoU of thin parts jumps pixel by pixel, and the reported distance is 1 - IoU of the
    silhouettes at the best θ (at ``config.resolution``).

    The search is a coarse pass over family samples (and ``init``, e.g. the source's θ), then bounded
    Nelder-Mead from the best few, on the continuous shape parameters (integers and colours stay
    those of the start).
    """
    import igl
    from scipy.optimize import minimize

    from apap_mi.synth import family as get_family
    from apap_mi.synth.family import ranges, shape_fields
    from apap_mi.synth.primitives import BuildError, union_arrays

    t0 = time.perf_counter()
    fam = get_family(category)
    V, F = _vf(mesh)
    planar = bool(np.allclose(V[:, 2], 0.0))
    V = _unit(V, planar)
    names = shape_fields(fam.params_type)
    lo = np.array([ranges(fam.params_type)[k][0] for k in names])
    hi = np.array([ranges(fam.params_type)[k][1] for k in names])
    X = sample_surface(V, F, config.n_samples, config.seed)
    tree = igl.AABB()  # the mesh's tree is built once; each family member's is small
    tree.init(V, F)
    evaluations = 0

    def member(params) -> tuple[np.ndarray, np.ndarray] | None:
        """The family member in the frame of comparison: unit cube, or its side view in the unit square."""
        try:
            Vf, Ff = union_arrays(fam.parts(params))
        except BuildError:
            return None
        Vf = _unit(Vf, False)
        if planar:
            Vf, Ff = _unit(Vf, True), _front_faces(Vf, Ff)
            Vf[:, 2] = 0.0
        return Vf, Ff

    def distance(params) -> float:
        nonlocal evaluations
        evaluations += 1
        m = member(params)
        if m is None:
            return np.inf
        Vf, Ff = m
        Y = sample_surface(Vf, Ff, config.n_samples, config.seed + 1)
        d_y = np.sqrt(tree.squared_distance(V, F, Y)[0])
        return 0.5 * float(point_surface_distance(X, Vf, Ff).mean() + d_y.mean())

    def with_u(base, u: np.ndarray):
        x = lo + np.clip(u, 0.0, 1.0) * (hi - lo)
        return dataclasses.replace(base, **{k: float(v) for k, v in zip(names, x)})

    max_evals = config.max_evals if config.max_evals is not None else (100 if planar else 40)
    candidates = [fam.sample(config.seed * 1000 + k) for k in range(config.n_candidates)]
    if init is not None:
        candidates.insert(0, init)
    scored = sorted(((distance(c), k, c) for k, c in enumerate(candidates)), key=lambda t: (t[0], t[1]))
    best_d, _, best = scored[0]
    for d0, _, base in scored[: config.starts]:
        u0 = (np.array([getattr(base, k) for k in names]) - lo) / (hi - lo)
        simplex = [u0]
        for i in range(len(u0)):  # a step of 0.15 along each axis, into the box
            v = u0.copy()
            v[i] += -0.15 if u0[i] > 0.5 else 0.15
            simplex.append(v)
        res = minimize(lambda u: distance(with_u(base, u)), u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(u0),
                       options={"maxfev": max_evals, "initial_simplex": np.asarray(simplex), "xatol": 1e-3, "fatol": 1e-6})
        if res.fun < best_d:
            best_d, best = float(res.fun), with_u(base, res.x)
    if planar:
        best_d = silhouette_iou_distance((V, F), member(best), config.resolution)
    return FamilyFit(distance=float(best_d), params=best, evaluations=evaluations, seconds=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------
# k-NN GIQA and features


def knn_giqa(features: np.ndarray, reference_features: np.ndarray, k: int = GIQA_K, eps: float = 1e-12) -> np.ndarray:
    """(N,) k-NN GIQA score of each feature row: Σ over its k nearest reference rows of 1 / d (L1 d).

    Args:
        features: (N, D) features of the images to score.
        reference_features: (M, D) features of the reference set (M >= k).
        k: neighbours (the paper uses 12).
        eps: floor on d, so an exact copy of a reference gives a large finite score.
    """
    features = np.asarray(features, dtype=np.float64)
    reference_features = np.asarray(reference_features, dtype=np.float64)
    if features.ndim != 2 or reference_features.ndim != 2 or features.shape[1] != reference_features.shape[1]:
        raise ValueError(f"features must be (N, D) and (M, D) with the same D, got {features.shape} and {reference_features.shape}")
    if not 1 <= k <= len(reference_features):
        raise ValueError(f"k = {k} needs at least k reference features, got {len(reference_features)}")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(reference_features).query(features, k=k, p=1)
    d = np.asarray(d).reshape(len(features), k)
    return (1.0 / np.maximum(d, eps)).sum(axis=1)


def _as_nhwc(images: np.ndarray) -> np.ndarray:
    images = np.asarray(images, dtype=np.float32)
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4:
        raise ValueError(f"images must be (N, H, W, 3) or (N, 3, H, W), got shape {images.shape}")
    if images.shape[1] == 3 and images.shape[-1] != 3:
        images = images.transpose(0, 2, 3, 1)
    if images.shape[-1] != 3:
        raise ValueError(f"images must have 3 colour channels, got shape {images.shape}")
    return images


def default_features(images: np.ndarray, size: int = 64) -> np.ndarray:
    """(N, D) features needing no download: HOG of the grey image and a tiny colour image.

    Each image (values in [0, 1], (N, H, W, 3) or (N, 3, H, W)) is resized to ``size`` squared; the
    feature is the HOG descriptor (8-pixel cells, 9 orientations, 2x2 blocks: shape and outline)
    followed by the image downsampled to 8x8 RGB (colour layout), the two parts weighted to equal L1
    mass on average. A stand-in for InceptionV3 features, which need weights this project cannot ship.
    """
    from skimage.feature import hog
    from skimage.transform import resize

    images = _as_nhwc(images)
    out = []
    for img in images:
        small = resize(img, (size, size), anti_aliasing=True)
        grey = small @ np.array([0.299, 0.587, 0.114])
        h = hog(grey, orientations=9, pixels_per_cell=(8, 8), cells_per_block=(2, 2), feature_vector=True)
        tiny = resize(small, (8, 8), anti_aliasing=True).ravel()
        out.append(np.concatenate([h / max(h.size, 1), tiny / tiny.size]))
    return np.asarray(out)


class TorchFeatures:
    """Features from a user-supplied torch network, e.g. InceptionV3's 2048-d pool layer.

    torchvision (and so its InceptionV3) cannot be installed beside our torch, and no weights can be
    downloaded here; export the network to TorchScript elsewhere and load it with
    :meth:`from_torchscript`. Images are resized to ``size`` squared, scaled by ``scale`` (255 for
    networks that take 0..255 input, as the FID Inception does) and fed as (N, 3, size, size); the
    output is flattened to (N, D).
    """

    def __init__(self, module, size: int = 299, scale: float = 1.0, device: str = "cpu", batch_size: int = 32):
        self.module = module.eval() if hasattr(module, "eval") else module
        self.size, self.scale, self.device, self.batch_size = size, scale, device, batch_size

    @staticmethod
    def from_torchscript(path, **kwargs) -> "TorchFeatures":
        import torch

        return TorchFeatures(torch.jit.load(str(path), map_location=kwargs.get("device", "cpu")), **kwargs)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        import torch
        import torch.nn.functional as Fnn

        x = torch.from_numpy(_as_nhwc(images)).permute(0, 3, 1, 2)
        out = []
        with torch.no_grad():
            for b in range(0, len(x), self.batch_size):
                xb = x[b : b + self.batch_size].to(self.device)
                xb = Fnn.interpolate(xb, size=(self.size, self.size), mode="bilinear", align_corners=False) * self.scale
                out.append(self.module(xb).reshape(len(xb), -1).double().cpu().numpy())
        return np.concatenate(out)


def canonical_renders(mesh: Mesh, resolution: int = 64, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """(V, R, R, 3) views for GIQA: the unlit side view of a 2D mesh, four shaded views of a 3D one.

    3D views turn the object by 0, 90, 180 and 270 degrees about +y, seen from 20 degrees above.
    """
    if mesh.is_planar:
        return render(mesh, resolution, background=background)[None]
    return np.stack([render(mesh, resolution, yaw, 20.0, background=background) for yaw in (0.0, 90.0, 180.0, 270.0)])


def giqa_scores(images: np.ndarray, reference_images: np.ndarray, k: int = GIQA_K,
                extractor: Callable[[np.ndarray], np.ndarray] = default_features) -> np.ndarray:
    """(N,) k-NN GIQA of images against reference images, through ``extractor`` (images -> (N, D))."""
    return knn_giqa(extractor(images), extractor(reference_images), k=k)
