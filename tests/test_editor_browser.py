"""`apap-mi edit` in a real browser: headless Chromium (software WebGL) loads the page and shows the mesh, a
click on the surface adds a handle whose marker is drawn, and dragging its gizmo moves the target."""

from __future__ import annotations

import base64
import io
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from devtools import DevToolsPipe, chromium_path

WINDOW = (1200, 800)


class Browser(DevToolsPipe):
    """One page in a software-WebGL Chromium of a fixed size."""

    def __init__(self, exe: str, profile: Path, size: tuple[int, int] = WINDOW):
        super().__init__(exe, profile, window=size, extra_flags=("--use-angle=swiftshader", "--enable-unsafe-swiftshader"))
        self.session = self.attach_page()
        self.send("Page.enable", session=self.session)
        self.send("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1],
                                                         "deviceScaleFactor": 1, "mobile": False}, session=self.session)

    def open(self, url: str, timeout: float = 60) -> None:
        """Navigate to ``url`` and wait for its load event."""
        self.events.clear()
        self.page("Page.navigate", {"url": url})
        end = time.time() + timeout
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
            self.events.append(self._message(max(0.1, end - time.time())))

    def page(self, method: str, params: dict | None = None, timeout: float = 30):
        return self.send(method, params, session=self.session, timeout=timeout)

    def js(self, expression: str):
        r = self.page("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 of the page as shown."""
        data = self.page("Page.captureScreenshot", {"format": "png"})["data"]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))

    def click(self, x: float, y: float) -> None:
        """A real left click at page coordinates (x, y)."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.page("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left", "clickCount": 1,
                                                   "buttons": 1 if kind == "mousePressed" else 0})
            time.sleep(0.05)


def wait_until(condition, timeout: float, what: str, step: float = 0.2):
    end = time.time() + timeout
    while time.time() < end:
        value = condition()
        if value is not None and value is not False:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


@pytest.fixture
def browser(tmp_path):
    exe = chromium_path()
    if exe is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    b = Browser(exe, tmp_path / "profile")
    yield b
    b.close()


def mesh_pixels(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: where the page shows the textured grid (its texture has no blue; the page is white or grey)."""
    r, g, b = (image[..., k].astype(int) for k in range(3))
    return (b < 60) & (np.maximum(r, g) > 60)


def project(camera, P: np.ndarray) -> tuple[float, float]:
    """Page coordinates of the point P (3,) seen by viser's camera (vertical field of view, +y up)."""
    position, look_at = np.asarray(camera.position), np.asarray(camera.look_at)
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    p = np.asarray(P) - position
    f = (WINDOW[1] / 2) / np.tan(camera.fov / 2)
    return WINDOW[0] / 2 + f * (p @ right) / (p @ forward), WINDOW[1] / 2 - f * (p @ up) / (p @ forward)


def drag(browser: Browser, start: tuple[float, float], end: tuple[float, float], steps: int = 10) -> None:
    """Press the left button at ``start``, move to ``end`` in ``steps``, release."""
    mouse = lambda kind, x, y, buttons: browser.page("Input.dispatchMouseEvent", {  # noqa: E731
        "type": kind, "x": x, "y": y, "button": "left", "buttons": buttons, "clickCount": 1})
    mouse("mouseMoved", *start, 0)
    time.sleep(0.3)  # the gizmo sees the pointer over its arrow
    mouse("mousePressed", *start, 1)
    for k in range(1, steps + 1):
        mouse("mouseMoved", start[0] + (end[0] - start[0]) * k / steps, start[1] + (end[1] - start[1]) * k / steps, 1)
        time.sleep(0.05)
    mouse("mouseReleased", *end, 0)


def test_click_on_the_mesh_in_chromium_adds_a_drawn_handle_and_its_gizmo_drags_the_target(browser, tmp_path):
    from apap_mi.editor.app import EditorApp
    from apap_mi.geometry import save_obj
    from conftest import grid_mesh

    save_obj(grid_mesh(8), tmp_path / "grid.obj")
    app = EditorApp(tmp_path / "grid.obj", out=tmp_path / "editor", port=0)
    try:
        browser.open(app.url)
        wait_until(lambda: app.server.get_clients(), 30, "the page to connect to the server")
        before = wait_until(lambda: (lambda im: im if mesh_pixels(im).sum() > 20000 else None)(browser.screenshot()),
                            60, "the mesh to be drawn", step=0.5)
        V = app.mesh.V
        vertex = int(np.argmin(np.linalg.norm(V - [-0.125, 0.125, 0.0], axis=1)))  # left of the middle
        x, y = project(app.server.initial_camera, V[vertex])
        assert mesh_pixels(before)[int(y), int(x)], "the mesh is not where the camera should show it"
        browser.click(x + 3, y + 2)  # a few pixels off: the click snaps to the vertex
        wait_until(lambda: "added handle 1" in app.last_message, 20, "the click to reach the server")
        assert [h.vertex for h in app.model.picks.handles] == [vertex]
        browser.page("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": 5, "y": WINDOW[1] - 5})
        rows, cols = np.mgrid[0:WINDOW[1], 0:WINDOW[0]]
        # the marker's radius is about 7 px here; the target's gizmo starts at its centre and points right
        # and up, so the lower left quarter of the disc shows the marker alone
        disc = ((rows - y) ** 2 + (cols - x) ** 2 <= 6 ** 2) & (rows > y + 1) & (cols < x - 1)

        def marker_drawn():
            after = browser.screenshot()
            changed = np.abs(after.astype(int) - before.astype(int)).sum(axis=2) > 60
            return after if changed[disc].mean() > 0.8 else None

        after = wait_until(marker_drawn, 20, "the handle marker to be drawn at the vertex", step=0.5)
        Image.fromarray(after).save(tmp_path / "editor.png")
        far = (rows - y) ** 2 + (cols - x) ** 2 > 150 ** 2
        changed = np.abs(after.astype(int) - before.astype(int)).sum(axis=2) > 60
        assert changed[far & mesh_pixels(before)].mean() < 0.01  # the rest of the mesh is as it was
        # drag the gizmo's y arrow up 80 px: the target follows, within the plane, as one undo step
        steps = len(app.model._undo)
        drag(browser, (x, y - 60), (x, y - 140))
        wait_until(lambda: "target" in app.last_message, 20, "the drag to reach the server")
        moved = np.asarray(app.model.picks.handles[0].target) - V[vertex]
        per_pixel = 2 * np.tan(app.server.initial_camera.fov / 2) * np.linalg.norm(
            np.asarray(app.server.initial_camera.position) - app.server.initial_camera.look_at) / WINDOW[1]
        assert moved[1] == pytest.approx(80 * per_pixel, rel=0.25) and abs(moved[0]) < 1e-6 and moved[2] == 0
        assert len(app.model._undo) == steps + 1
    finally:
        app.stop()
