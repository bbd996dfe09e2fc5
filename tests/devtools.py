"""Headless Chromium driven through the DevTools protocol over pipes (no driver needed), for the page tests."""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

BASE_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync")
"""Flags every test browser gets: no network of its own, nothing kept between runs."""


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class DevToolsPipe:
    """Chromium started with --remote-debugging-pipe: commands on its fd 3, replies on its fd 4."""

    def __init__(self, exe: str, profile: Path, window: tuple[int, int], extra_flags: tuple[str, ...] = ()):
        import fcntl

        cmd_r, cmd_w = os.pipe()
        out_r, out_w = os.pipe()
        high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (cmd_r, out_w)]

        def child():  # in the child before exec: the pipe ends where Chromium expects them
            os.dup2(high[0], 3)
            os.dup2(high[1], 4)

        flags = [*BASE_FLAGS, *extra_flags, f"--user-data-dir={profile}", "--remote-debugging-pipe",
                 f"--window-size={window[0]},{window[1]}", "about:blank"]
        self.proc = subprocess.Popen([exe, *flags], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, preexec_fn=child, close_fds=False)
        for fd in (cmd_r, out_w, *high):
            os.close(fd)
        self._w, self._r = os.fdopen(cmd_w, "wb", buffering=0), out_r
        self._buf, self._id, self.events = b"", 0, []

    def _message(self, timeout: float) -> dict:
        end = time.time() + timeout
        while b"\0" not in self._buf:
            if not select.select([self._r], [], [], max(0.0, end - time.time()))[0]:
                raise TimeoutError("Chromium did not answer")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed the pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 20):
        """Send one command and return its result; events that arrive meanwhile are kept in ``events``."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self._w.write(json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._message(timeout)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def attach_page(self) -> str:
        """Open a blank page target and attach to it; returns the session id."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        return self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
            self.proc.wait(10)
        except (RuntimeError, TimeoutError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        self._w.close()
        os.close(self._r)
