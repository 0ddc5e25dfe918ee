"""Shared fixtures: where the real logs and the sample logs are."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the real logs live beside the project (../shared/data/real), or where MAPREVIEW_REAL_DATA says
REAL_DATA = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
SAMPLE_LOGS = ROOT / "sample_logs"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of real recorded logs (see its README); skips when it is absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real logs not found at {REAL_DATA} (they live beside the project, not in it)")
    return REAL_DATA


@pytest.fixture(scope="session")
def sample_logs() -> Path:
    return SAMPLE_LOGS


@pytest.fixture(scope="module")
def forest_log(sample_logs: Path) -> Path:
    """The sample forest flight (or ``MAPREVIEW_FOREST_LOG``); skips when it is missing."""
    log = Path(os.environ.get("MAPREVIEW_FOREST_LOG", sample_logs / "forest_loop.mcap"))
    if not log.exists():
        pytest.skip(f"sample log {log} is missing (make it with `mapreview simulate --out {log}`)")
    return log


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium through Playwright, one per test module."""
    from webtools import CHROMIUM, CHROMIUM_ARGS

    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True, timeout=60_000)
        yield b
        b.close()


@pytest.fixture(scope="module")
def app(sample_logs: Path, tmp_path_factory: pytest.TempPathFactory):
    """The review app on the sample forest log, ready (one per test module)."""
    from mapreview.config import Config
    from mapreview.web.app import ReviewApp

    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing (make it with `mapreview simulate --out {log}`)")
    a = ReviewApp([log], Config().with_overrides("web", port=0), out_dir=tmp_path_factory.mktemp("review") / "out").start()
    try:
        assert a.wait_ready(900), a.error
        assert len(a.session.loops) >= 6
        yield a
    finally:
        a.stop()


@pytest.fixture
def server():
    """A viser server on a free loopback port (no browser), stopped after the test."""
    viser = pytest.importorskip("viser")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    yield srv
    srv.stop()
