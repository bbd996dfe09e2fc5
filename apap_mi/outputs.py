"""What a deformation run leaves in its output folder, written atomically.

``deformed.obj`` (+ .mtl, texture) in the input's units, ``report.json``, ``summary.png`` (source and
result from each view with handle/anchor/arrow markers), ``optim.gif``, ``loss.png`` and the
``state.pt`` checkpoint. ``report.json`` is written last: a folder without it is not a finished run
(:func:`apap_mi.fileio.is_complete`, the one test of that).
"""

from __future__ import annotations

import dataclasses
import io
import json
import platform
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from apap_mi.fileio import atomic_write_bytes
from apap_mi.geometry.mesh import Mesh, save_obj

if TYPE_CHECKING:
    from apap_mi.config import DeformConfig

OUTPUT_FILES = ("report.json", "deformed.obj", "deformed.mtl", "deformed_texture.png", "summary.png", "optim.gif", "loss.png")
WHITE = (1.0, 1.0, 1.0)
INIT_NAMES = {"arap": "ARAP init", "poisson": "Poisson init", "transforms": "transforms init",
              "transforms_poisson": "transforms + Poisson init"}  # FirstStage variants, as labels


def atomic_write_json(path: Path, data) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=2, default=_json_default) + "\n").encode())


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(to_uint8(image)).save(buf, format="PNG")
    return buf.getvalue()


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def remove_previous_outputs(out: Path, keep_state: bool) -> None:
    """Delete a previous run's outputs so a failed run never looks complete (the LoRA cache stays)."""
    for name in OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    if not keep_state:
        (out / "state.pt").unlink(missing_ok=True)
        frames = out / "frames"
        if frames.is_dir():
            for f in frames.glob("*.png"):
                f.unlink()


def picture_look(mesh: Mesh, look: str, dim: str) -> str:
    """Look of the pictures (summary.png, optim.gif) of ``mesh`` seen with the ``dim`` rig ('2d'/'3d').

    'shaded' for a 3D view of a mesh with neither texture nor vertex colours, which the unlit look
    shows as one flat colour inside its outline; otherwise ``look``, the look the prior sees.
    """
    if dim == "3d" and not mesh.has_texture and mesh.colors is None:
        return "shaded"
    return look


def picture_renderer(mesh: Mesh, dim: str, resolution: int, look: str = "unlit", spp: int = 4,
                     variant: str = "llvm_ad_rgb"):
    """The :class:`~apap_mi.render.Renderer` of the pictures: the ``dim`` rig in :func:`picture_look`'s look.

    At least 4 samples per pixel, 16 when shaded: the key light is sampled, and fewer samples leave
    the pictures grainy.
    """
    from apap_mi.render import Renderer

    look = picture_look(mesh, look, dim)
    return Renderer(mesh, views=dim, resolution=resolution, spp=max(spp, 16 if look == "shaded" else 4), look=look,
                    variant=variant)


def method_name(config: "DeformConfig") -> str:
    """Name of the method a resolved config runs, as summary.png and report.json label its result.

    'APAP' is Alg. 1 (FirstStage by L_h, then the SecondStage); 'L_h only' is the FirstStage alone
    (``stages='first'`` or prior 'none'). A Table 1 FirstStage variant is named in brackets, or
    alone without the SecondStage; ``stages='second'`` starts from J_0 whatever ``init`` says, except
    the turning inits, which change J_0 itself ('transforms' then runs L_h as the FirstStage).
    """
    from apap_mi.options import TURNING_INITS

    turning = config.init in TURNING_INITS
    init = "lh" if config.stages == "second" and not turning else config.init  # as deform() starts J
    if not config.runs_second_stage:
        if init == "transforms":
            return f"L_h only ({INIT_NAMES[init]})"
        return "L_h only" if init == "lh" else INIT_NAMES[init]
    if config.stages == "second" and turning:
        return f"APAP (SecondStage only, {INIT_NAMES[init]})"
    if config.stages == "second":
        return "APAP (SecondStage only)"
    return "APAP" if init == "lh" else f"APAP ({INIT_NAMES[init]})"


def render_view(renderer, V: np.ndarray | torch.Tensor, view: int, seed: int = 0) -> np.ndarray:
    """(H, W, 3) picture of the mesh with vertices V over white, no gradients."""
    Vt = torch.as_tensor(np.asarray(V) if not torch.is_tensor(V) else V.detach().cpu(), dtype=torch.float32)
    with torch.no_grad():
        rgb, _ = renderer(Vt, view=view, seed=seed, background=torch.tensor(WHITE), need_mask=False)
    return rgb.detach().cpu().numpy()


class FrameRecorder:
    """Keeps one picture every few iterations as ``frames/<stage>_<iteration>.png`` (survives resume)."""

    def __init__(self, directory: Path, renderer):
        self.directory = directory
        self.renderer = renderer
        directory.mkdir(parents=True, exist_ok=True)

    def add(self, stage: int, iteration: int, V: torch.Tensor) -> None:
        image = render_view(self.renderer, V, view=0)
        atomic_write_bytes(self.directory / f"{stage}_{iteration:05d}.png", png_bytes(image))

    def frames(self) -> list[Path]:
        return sorted(self.directory.glob("*.png"))


def write_gif(frames: list[Path], path: Path, fps: int = 12) -> bool:
    if not frames:
        return False
    import imageio.v2 as imageio

    images = [imageio.imread(f) for f in frames]
    buf = io.BytesIO()
    imageio.mimsave(buf, images, format="GIF", duration=1.0 / fps, loop=0)
    atomic_write_bytes(path, buf.getvalue())
    return True


def loss_plot(history: dict[str, list[float]], path: Path) -> None:
    """L_h and L_SDS per iteration, stages marked (log scale for L_h)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = np.arange(1, len(history["L_h"]) + 1)
    stage = np.asarray(history["stage"])
    fig, ax1 = plt.subplots(figsize=(7, 3.6), dpi=110)
    ax1.semilogy(it, np.maximum(history["L_h"], 1e-16), color="tab:red", label="L_h")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("L_h", color="tab:red")
    if np.any(stage == 2):
        ax2 = ax1.twinx()
        m = stage == 2
        ax2.plot(it[m], np.asarray(history["L_sds"])[m], color="tab:blue", alpha=0.6, lw=0.8, label="L_SDS")
        ax2.set_ylabel("L_SDS", color="tab:blue")
        ax1.axvline(int(np.argmax(m)) + 0.5, color="grey", ls="--", lw=0.8)
    ax1.set_title("APAP optimisation: stage 1 (L_h) | stage 2 (L_h + L_SDS)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def summary_image(renderer, source: Mesh, results: list[tuple[str, np.ndarray]], edit, label: bool = True) -> np.ndarray:
    """Rows = views; columns = source (handles at their sources) then each result (handles moved).

    Handles red, anchors green, the edit as a grey arrow from handle to target (as the paper's figures).
    """
    from apap_mi.render import annotate

    hid, T_h = edit.handle_ids, edit.handle_targets
    aid = edit.anchor_ids
    rows = []
    for view in range(renderer.num_views):
        cols = [annotate(render_view(renderer, source.V, view), renderer, view, source.V[hid], T_h, source.V[aid])]
        for _, V in results:
            cols.append(annotate(render_view(renderer, V, view), renderer, view, V[hid], T_h, V[aid]))
        rows.append(np.concatenate(cols, axis=1))
    image = np.concatenate(rows, axis=0)
    if label:
        image = _label_columns(image, ["source"] + [name for name, _ in results])
    return image


def _label_columns(image: np.ndarray, names: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    band = 18
    canvas = Image.new("RGB", (w, h + band), (255, 255, 255))
    canvas.paste(Image.fromarray(to_uint8(image)), (0, band))
    draw = ImageDraw.Draw(canvas)
    cw = w // len(names)
    for i, name in enumerate(names):
        draw.text((i * cw + 4, 3), name, fill=(0, 0, 0))
    return np.asarray(canvas, dtype=np.float32) / 255.0


def report_dict(source: Mesh, edit, result, prior_name: str, lora_info, sds: dict | None = None) -> dict:
    h = result.history
    last = {k: (h[k][-1] if h[k] else None) for k in ("L_h", "L_sds")}
    return {
        "status": "complete",
        "method": method_name(result.config),
        "mesh": {"name": source.name, "object_name": result.config.object_name, "vertices": len(source.V),
                 "faces": len(source.F), "planar": source.is_planar, "repairs": source.log},
        "prior": prior_name,
        "preset": result.config.preset,
        "sds": sds,
        "config": dataclasses.asdict(result.config),
        "seeds": {"seed": result.config.seed},
        "edit": {"handles": len(edit.handle_ids), "anchors": len(edit.anchor_ids),
                 "region_handles": len(result.edit.handle_ids), "region_anchors": len(result.edit.anchor_ids),
                 "ground_contact": result.contact_vertices, "mirror_planes": list(result.mirror_planes)},
        "iterations": {"first": sum(1 for s in h["stage"] if s == 1), "second": sum(1 for s in h["stage"] if s == 2)},
        "seconds": result.seconds,
        "handle_error_before": result.handle_error_before,
        "handle_error_after": result.handle_error_after,
        "final_losses": last,
        "lora": lora_info,
        "safeguards": result.safeguards.to_dict(),
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "processor": platform.machine()},
    }


def write_all(out: Path, source: Mesh, edit, result, renderer, frames: FrameRecorder | None, prior_name: str,
              lora_info=None, extra_results: list[tuple[str, np.ndarray]] | None = None, sds: dict | None = None) -> dict:
    """Write every output file of a run; ``report.json`` last. ``sds``: the prior's SDS settings, when used."""
    save_obj(result.mesh, out / "deformed.obj")
    if renderer is not None:
        results = [(method_name(result.config), result.mesh.V)] + list(extra_results or [])
        atomic_write_bytes(out / "summary.png", png_bytes(summary_image(renderer, source, results, edit)))
        if frames is not None:
            write_gif(frames.frames(), out / "optim.gif")
    if result.history["L_h"]:
        loss_plot(result.history, out / "loss.png")
    report = report_dict(source, edit, result, prior_name, lora_info, sds)
    atomic_write_json(out / "report.json", report)
    return report
