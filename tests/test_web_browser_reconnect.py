"""A reviewer's tab across a server restart, in headless Chromium: the page says at once that
the connection is lost, and once a server is back on the same port it resynchronizes (viser's
own reconnect, or a reload) and works again — the banner and the alive answer come from
mapreview.web.page."""

from __future__ import annotations

import time
import urllib.request

import pytest
from webtools import CHROMIUM, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.web.page import ALIVE_PATH

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's Chromium is not installed at /usr/bin/chromium (apt-get install chromium)"),
]


def _start(log, out, port: int = 0):
    from mapreview.web.app import ReviewApp

    app = ReviewApp([log], Config().with_overrides("web", port=port), out_dir=out).start()
    assert app.wait_ready(900), app.error
    return app


def _banner(page) -> str:
    """The connection banner's text ('' while hidden or absent)."""
    return page.evaluate("() => { const b = document.getElementById('mapreview-connection'); return b && b.style.display !== 'none' ? b.textContent : ''; }")


def test_a_tab_survives_a_server_restart(forest_log, browser, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    app = _start(forest_log, out)
    port, boot = app.port, app.page.boot_id
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{ALIVE_PATH}", timeout=30) as r:
        assert r.read().decode() == boot
    page = open_page(browser, app)
    try:
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        assert page.evaluate("() => !!document.getElementById('mapreview-connection')")  # the script runs in viser's page
        assert _banner(page) == ""
        page.get_by_role("button", name="Next ▶").click()
        until(lambda: app.selected is not None)

        # twice: a tab with the focus (viser reconnects by itself), then a tab in the background
        # (viser waits for the focus; the page script reloads the page)
        for background in (False, True):
            page.evaluate("() => { window.__beforeRestart = true; }")
            if background:
                page.evaluate("() => { document.hasFocus = () => false; window.dispatchEvent(new Event('blur')); }")
            app.stop()  # the server goes away
            t0 = time.monotonic()
            until(lambda: "Connection to the review server lost" in _banner(page), 60.0)
            noticed = time.monotonic() - t0
            page.wait_for_timeout(3000)  # the server stays away a while: the banner stays
            assert "reconnecting" in _banner(page)

            app = _start(forest_log, out, port)  # back on the same port, a new server (new start id)
            assert app.page.boot_id != boot
            boot = app.page.boot_id
            t1 = time.monotonic()
            until(lambda a=app: len(a.server.get_clients()) >= 1, 120.0)
            page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
            until(lambda: "lost" not in _banner(page), 120.0)
            back = time.monotonic() - t1
            reloaded = page.evaluate("() => !window.__beforeRestart")
            print(f"{'background' if background else 'focused'} tab: connection loss shown after {noticed:.2f} s; "
                  f"page live again {back:.2f} s after the server was back ({'reloaded' if reloaded else 'viser reconnected'})")
            assert reloaded == background
            # the page works again: its buttons reach the new server
            dismiss_notifications(page)
            page.get_by_role("button", name="Next ▶").click()
            until(lambda a=app: a.selected is not None, 120.0)
    finally:
        page.close()
        app.stop()
