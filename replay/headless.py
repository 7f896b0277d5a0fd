"""Rerun's viewer without a window: open a recording, read the views' error reports, take
screenshots (for the tests and for the screenshots in ``docs/``).

The headless viewer renders with Vulkan; on a machine without a GPU, Mesa's software driver
(lavapipe, Debian package ``mesa-vulkan-drivers``) serves. :func:`unavailable` says why the
viewer cannot start here, None if it can.

Rerun 0.41 has no API call for the viewer's theme. :func:`set_theme` switches it as a person
would: it opens the settings page and clicks the theme's button, through the viewer's own UI
automation (``rerun viewer-mcp``, a Model Context Protocol server on standard input/output whose
``click`` tool presses a widget found by its accessible label).
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from replay.sinks import LOOPBACK, answers, viewer_binary
from scps.errors import FieldError

#: where Vulkan drivers register themselves (Linux)
VULKAN_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")
#: how long a recording takes to load and draw after ``open``, and after a time change, seconds
LOAD_WAIT_S = 4.0
SETTLE_WAIT_S = 2.0
#: the viewer's themes, as its settings page labels their buttons
THEMES: dict[str, str] = {"dark": "Dark", "light": "Light"}
#: how long one request to ``rerun viewer-mcp`` may take, seconds
MCP_TIMEOUT_S = 30.0
#: where the pointer is left after a click: the empty middle of the top bar (logical points)
POINTER_PARKING = (1300.0, 12.0)


def unavailable() -> str | None:
    """Why a headless viewer cannot start on this machine, None if it can."""
    try:
        from rerun.experimental import ViewerClient  # noqa: F401
    except ImportError:
        return "rerun-sdk without rerun.experimental.ViewerClient"
    if viewer_binary() is None:
        return "no Rerun viewer binary (rerun_cli/rerun or rerun on PATH)"
    if not any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in VULKAN_ICD_DIRS):
        return ("no Vulkan driver (install Mesa's software one: apt-get install "
                "mesa-vulkan-drivers libvulkan1)")
    return None


@dataclass(frozen=True)
class View:
    """A view of the open recording as the viewer reports it."""

    view_id: str
    name: str
    view_class: str
    origin: str
    reports: tuple[str, ...]


@contextmanager
def headless_viewer(port: int) -> Iterator[Any]:
    """A headless viewer listening on 127.0.0.1:``port``, stopped on exit.

    Raises:
        RuntimeError: :func:`unavailable` gives a reason, or the port is taken.
    """
    reason = unavailable()
    if reason is not None:
        raise RuntimeError(f"no headless Rerun viewer: {reason}")
    if answers(LOOPBACK, port, timeout_s=0.5) is None:
        raise RuntimeError(f"port {port} is already in use")
    from rerun.experimental import ViewerClient

    os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True,
                                executable_path=str(viewer_binary()))
    try:
        yield viewer
    finally:
        viewer.quit()


def open_recording(viewer: Any, path: Path) -> list[View]:
    """Open ``path`` in the viewer with its blueprint and return its views once drawn."""
    viewer.open(str(Path(path).resolve()))
    time.sleep(LOAD_WAIT_S)
    return views(viewer)


def views(viewer: Any) -> list[View]:
    """The open recording's views with the viewer's error reports for each."""
    return [View(str(v.view_id), v.name, v.view_class, str(v.origin),
                 tuple(str(r) for r in v.reports or ()))
            for v in viewer.get_state().views]


def screenshot(viewer: Any, step: int, out: Path, timeline: str = "step") -> None:
    """Pause the open recording at ``step`` and save the whole window to ``out`` (PNG)."""
    viewer.set_time(timeline, sequence=step, play_state="paused")
    time.sleep(SETTLE_WAIT_S)
    viewer.save_screenshot(str(out))


class UiDriver:
    """``rerun viewer-mcp`` connected to the viewer on 127.0.0.1:``port``: JSON-RPC requests over
    its standard input/output, each answered within :data:`MCP_TIMEOUT_S` or an error.

    Use as a context manager; the server process is stopped on exit.
    """

    def __init__(self, port: int) -> None:
        binary = viewer_binary()
        if binary is None:
            raise RuntimeError("no Rerun viewer binary for viewer-mcp")
        self._process = subprocess.Popen(
            [str(binary), "viewer-mcp", "--endpoint", f"http://{LOOPBACK}:{port}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self._id = 0

    def __enter__(self) -> UiDriver:
        try:
            self.request("initialize", {"protocolVersion": "2025-06-18", "capabilities": {},
                                        "clientInfo": {"name": "scps", "version": "1"}})
            self._send({"jsonrpc": "2.0", "method": "notifications/initialized"})
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the server (terminate, then kill after 5 s)."""
        if self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()

    def _send(self, message: dict[str, Any]) -> None:
        assert self._process.stdin is not None
        self._process.stdin.write(json.dumps(message) + "\n")
        self._process.stdin.flush()

    def request(self, method: str, params: dict[str, Any]) -> dict[str, Any]:
        """Send one request and return its ``result``.

        Raises:
            RuntimeError: an error answer, a closed server, or no answer in time.
        """
        self._id += 1
        self._send({"jsonrpc": "2.0", "id": self._id, "method": method, "params": params})
        deadline = time.monotonic() + MCP_TIMEOUT_S
        stdout = self._process.stdout
        assert stdout is not None
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([stdout], [], [], left)[0]:
                raise RuntimeError(f"viewer-mcp: no answer to {method} in {MCP_TIMEOUT_S:g} s")
            line = stdout.readline()
            if not line:
                raise RuntimeError(f"viewer-mcp exited while answering {method}")
            answer = json.loads(line)
            if answer.get("id") != self._id:
                continue  # a notification
            if "error" in answer:
                raise RuntimeError(f"viewer-mcp {method}: {answer['error']}")
            result: dict[str, Any] = answer["result"]
            return result

    def tool(self, name: str, arguments: dict[str, Any]) -> None:
        """Call one of the server's tools; raise RuntimeError if it reports an error."""
        result = self.request("tools/call", {"name": name, "arguments": arguments})
        if result.get("isError"):
            raise RuntimeError(f"viewer-mcp {name} {arguments}: {result.get('content')}")

    def click(self, label: str) -> None:
        """Click the widget whose accessible label contains ``label``."""
        self.tool("click", {"label_contains": label})

    def hover(self, x: float, y: float) -> None:
        """Move the pointer to (x, y), logical points from the window's top left."""
        self.tool("hover", {"pos": {"x": x, "y": y}})


def set_theme(viewer: Any, port: int, theme: str) -> None:
    """Switch the viewer on 127.0.0.1:``port`` to ``theme`` (a key of :data:`THEMES`) and return
    to the recording it showed.

    Raises:
        FieldError: an unknown theme.
        RuntimeError: the viewer's UI automation failed.
    """
    if theme not in THEMES:
        raise FieldError("theme", f"must be one of {', '.join(THEMES)}, got {theme!r}")
    location = viewer.get_location()
    with UiDriver(port) as ui:
        viewer.run_command("ui.open_settings")
        time.sleep(1.0)
        ui.click(THEMES[theme])
        ui.hover(*POINTER_PARKING)  # off the views: a pointer over a view highlights what it hovers
    viewer.set_location(location)
    time.sleep(SETTLE_WAIT_S)
