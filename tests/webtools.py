"""Helpers of the review app's tests: headless Chromium (its path, flags and the marks of a test
that needs it), a page on the app, waiting for a condition, and WebSocket clients that stand in
for browsers. The ``browser`` and ``forest_log`` fixtures are in conftest.py."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
]
RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"

# pytestmark of a test module that drives Chromium
BROWSER_MARKS = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's Chromium is not installed at /usr/bin/chromium (apt-get install chromium)"),
]


def until(condition: Callable[[], object], timeout_s: float = 120.0, what: str = "the server") -> None:
    """Poll ``condition`` until it is true; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def open_page(browser: Any, app: Any, *, small: bool = False) -> Any:
    """A new page on the app (a small window for a second reviewer: software WebGL renders
    every frame on the CPU)."""
    size = {"width": 800, "height": 600} if small else {"width": 1280, "height": 800}
    page = browser.new_page(viewport=size, accept_downloads=True)
    page.set_default_timeout(120_000)
    page.goto(app.url)
    return page


def dismiss_notifications(page: Any) -> None:
    """Close the toasts (e.g. viser's software-WebGL warning) before a screenshot."""
    for button in page.locator("[class*='Notification'] button").all():
        try:
            button.click(timeout=2_000)
        except Exception:  # gone already
            pass


class Browsers:
    """``n`` WebSocket clients that keep reading what the server sends, on their own loop.
    ``client(k)`` is the server's handle of the ``k``-th; ``send(k, message)`` sends a viser
    message from it, as its browser would (a GUI input's new value, a click in the scene)."""

    def __init__(self, app: Any, n: int) -> None:
        self.app, self.n, self.received = app, n, [0] * n
        self.ids: list[int] = []  # the server's client id of each, in order
        self._ws: dict[int, Any] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    async def _client(self, k: int) -> None:
        import msgspec
        import viser
        from viser import _messages
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed

        url = f"ws://127.0.0.1:{self.app.port}/"
        async with connect(url, subprotocols=[f"viser-v{viser.__version__}"], origin=url.replace("ws", "http", 1).rstrip("/"), max_size=None, open_timeout=60) as ws:
            # viser counts a client as connected once it reports its camera, as a browser does
            camera = _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 30.0), fov=1.0, near=0.01, far=1000.0,
                image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
            await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
            self._ws[k] = ws
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.2)
                    self.received[k] += 1
                except TimeoutError:
                    pass
                except ConnectionClosed:
                    return

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        tasks = []
        for k in range(self.n):  # one after the other, to know which server client each is
            before = set(self.app.server.get_clients())
            tasks.append(asyncio.create_task(self._client(k)))
            deadline = time.monotonic() + 120
            while not (new := set(self.app.server.get_clients()) - before) and not tasks[-1].done() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            self.ids.append(min(new) if new else -1)
        await asyncio.gather(*tasks)

    def client(self, k: int) -> Any:
        """The server's ClientHandle of the ``k``-th client."""
        return self.app.server.get_clients()[self.ids[k]]

    def send(self, k: int, message: Any) -> None:
        """Send viser ``message`` (a ``viser._messages`` message) from the ``k``-th client."""
        import msgspec

        assert self._loop is not None and k in self._ws, "client not connected"
        data = msgspec.msgpack.encode(message.as_serializable_dict())
        asyncio.run_coroutine_threadsafe(self._ws[k].send(data), self._loop).result(60)

    def __enter__(self) -> Browsers:
        self._thread.start()
        deadline = time.monotonic() + 120
        while len(self.ids) < self.n or len(self.app.server.get_clients()) < self.n:
            assert time.monotonic() < deadline, "clients did not connect"
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)
