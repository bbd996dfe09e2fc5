"""Markers on pictures, as in the paper's figures: handles red, anchors green, edits as grey arrows."""

from __future__ import annotations

import numpy as np

HANDLE_RGB = (230, 30, 30)
ANCHOR_RGB = (30, 180, 60)
ARROW_RGB = (128, 128, 128)


def _points(x, name: str) -> np.ndarray:
    P = np.asarray(x if x is not None else np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} contain NaN or Inf")
    return P


def annotate(image: np.ndarray, renderer, view: int, handles: np.ndarray, targets: np.ndarray,
             anchors: np.ndarray | None = None) -> np.ndarray:
    """Draw the deformation's markers over a render of ``view``.

    Args:
        image: (H, W, 3) values in [0, 1], rendered by ``renderer`` (or any picture of the same view
            and aspect: marker positions are scaled by W / renderer.resolution).
        renderer: anything with ``project(points (N, 3), view) -> (N, 2)`` pixels and ``resolution``.
        handles: (N, 3) handle positions; targets: (N, 3) where each handle is asked to go;
        anchors: (M, 3) fixed vertices.
    Returns:
        (H, W, 3) float32 in [0, 1]: a grey arrow from each handle to its target, anchors as green
        dots, handles as red dots on top. Points behind the camera are left out.
    """
    from PIL import Image, ImageDraw

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {img.shape}")
    H_pts, T_pts, A_pts = _points(handles, "handles"), _points(targets, "targets"), _points(anchors, "anchors")
    if len(H_pts) != len(T_pts):
        raise ValueError(f"one target per handle: got {len(H_pts)} handles and {len(T_pts)} targets")
    height, width = img.shape[:2]
    scale = width / float(renderer.resolution)
    h_px = renderer.project(H_pts, view) * scale
    t_px = renderer.project(T_pts, view) * scale
    a_px = renderer.project(A_pts, view) * scale

    pil = Image.fromarray((np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
    draw = ImageDraw.Draw(pil)
    radius = max(2.0, width / 96.0)
    line = max(1, int(round(width / 256.0)))
    for (x0, y0), (x1, y1) in zip(h_px, t_px):
        if not np.all(np.isfinite([x0, y0, x1, y1])):
            continue
        draw.line([(x0, y0), (x1, y1)], fill=ARROW_RGB, width=line)
        d = np.array([x1 - x0, y1 - y0])
        length = float(np.linalg.norm(d))
        if length > 1e-6:  # arrow head: a triangle at the target, pointing along the edit
            d /= length
            n = np.array([-d[1], d[0]])
            size = min(3.0 * radius, 0.5 * length)
            tip = np.array([x1, y1])
            base = tip - size * d
            head = [tuple(tip), tuple(base + 0.5 * size * n), tuple(base - 0.5 * size * n)]
            draw.polygon(head, fill=ARROW_RGB)
    for pts, rgb in ((a_px, ANCHOR_RGB), (h_px, HANDLE_RGB)):
        for x, y in pts:
            if np.isfinite(x) and np.isfinite(y):
                draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=rgb)
    return np.asarray(pil, dtype=np.float32) / 255.0
