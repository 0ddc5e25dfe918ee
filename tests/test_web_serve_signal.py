"""``mapreview serve`` stops on Ctrl-C after a log was opened from the Log tab.

The server runs as the CLI in a subprocess; a WebSocket client does what a browser's Log tab
does (types a log's path, presses *Open log*), and once the second log is processing the test
sends SIGINT. The server used to take seconds to end after a log switch (the interpreter tearing
down the loaded logs); it must end at all, promptly, with exit code 0. A log with fewer
keyframes than the first also used to fail to draw (the scene kept the first log's heights)."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


class _Page:
    """A WebSocket client that reads viser's messages like the page does: the GUI widgets
    (uuid -> label, contents) and their updates; ``send`` sends a widget's new value."""

    def __init__(self, port: int) -> None:
        self.url = f"ws://127.0.0.1:{port}/"
        self.labels: dict[str, str] = {}  # uuid -> label of inputs and buttons
        self.content: dict[str, str] = {}  # uuid -> markdown of text panels
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ws: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    def _take(self, msg: dict[str, Any]) -> None:
        uuid = msg.get("uuid")
        fields = msg.get("updates") if msg.get("type") == "GuiUpdateMessage" else msg.get("props")
        if uuid is None or not isinstance(fields, dict):
            return
        if "label" in fields:
            self.labels[uuid] = str(fields["label"])
        for key in ("_markdown", "content"):  # markdown panels send their text as _markdown, HTML as content
            if key in fields:
                self.content[uuid] = str(fields[key])

    async def _run(self) -> None:
        import msgspec
        import viser
        import zstandard
        from viser import _messages
        from websockets.asyncio.client import connect

        self._loop = asyncio.get_running_loop()
        async with connect(self.url, subprotocols=[f"viser-v{viser.__version__}"], origin=self.url.replace("ws", "http", 1).rstrip("/"), max_size=None, open_timeout=60) as ws:
            camera = _messages.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 30.0), fov=1.0, near=0.01, far=1000.0,
                image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
            await ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
            self._ws = ws
            unzip = zstandard.ZstdDecompressor()
            while not self._stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except Exception:  # the server went away
                    return
                size, n = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                batch = msgspec.msgpack.decode(unzip.decompress(raw[16:16 + n], max_output_size=size))
                for msg in batch["messages"]:
                    self._take(msg)

    def __enter__(self) -> _Page:
        self._thread.start()
        _until(lambda: self._ws is not None, 120, "the page's connection")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def uuid(self, label: str) -> str:
        return next(u for u, v in self.labels.items() if v == label)

    def texts(self) -> str:
        return "\n".join(self.content.values())

    def send(self, uuid: str, value: object) -> None:
        import msgspec
        from viser import _messages

        assert self._loop is not None
        data = msgspec.msgpack.encode(_messages.GuiUpdateMessage(uuid, {"value": value}).as_serializable_dict())
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(60)


def _until(condition: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def test_serve_stops_on_sigint_after_a_log_switch(sample_logs: Path, tmp_path: Path) -> None:
    first, second = sample_logs / "indoor.mcap", sample_logs / "forest_loop.mcap"
    if not (first.exists() and second.exists()):
        pytest.skip(f"sample logs {first.name} and {second.name} are missing (make them with `mapreview simulate`)")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "mapreview.cli", "serve", str(first), "--port", "0", "--out", str(tmp_path / "out"), "--logs-root", str(sample_logs)]
    # Ctrl-C as a terminal sends it: SIGINT at its default (a shell's background job inherits it ignored)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr or ()), daemon=True)
    reader.start()
    try:
        _until(lambda: any("review app: http" in x for x in lines) or proc.poll() is not None, 300, "the server's address")
        port = int(re.search(r"review app: http://[^:]+:(\d+)/", "".join(lines)).group(1))  # type: ignore[union-attr]
        with _Page(port) as page:
            _until(lambda: "**Reviewing** indoor.mcap" in page.texts() or proc.poll() is not None, 900, "the first log's review")
            assert proc.poll() is None, "".join(lines)[-3000:]
            page.send(page.uuid("Log file(s)"), second.name)  # the Log tab: type the path, press Open log
            time.sleep(0.5)
            page.send(page.uuid("Open log"), True)
            _until(lambda: "**Processing** forest_loop.mcap" in page.texts() or proc.poll() is not None, 300, "the second log processing")
            assert proc.poll() is None, "".join(lines)[-3000:]
            time.sleep(3.0)  # into the second log's stages
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            try:
                code = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pytest.fail(f"the server did not stop within 60 s of SIGINT after a log switch; its log:\n{''.join(lines)[-3000:]}")
            took = time.monotonic() - t0
        print(f"SIGINT after a log switch: the server ended after {took:.2f} s (exit code {code})")
        assert code == 0, "".join(lines)[-3000:]
        assert took < 30.0, f"the server took {took:.1f} s to end after SIGINT"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_a_second_log_with_other_keyframes_draws(app: Any, sample_logs: Path) -> None:
    """The app fixture's forest log, then the indoor log (another number of keyframes) opened
    as from the Log tab: it reviews (it used to fail drawing with the first log's heights)."""
    second = sample_logs / "indoor.mcap"
    if not second.exists():
        pytest.skip(f"sample log {second} is missing")
    n_first = len(app.result.frontend)
    app.open([second])
    assert app.wait_ready(900), app.error
    assert len(app.result.frontend) != n_first and app.state == "ready"
    assert len(app.scene.z_m) == len(app.result.frontend)
    app.open(app._initial[0])  # back to the fixture's log for the module's other tests
    assert app.wait_ready(900), app.error
