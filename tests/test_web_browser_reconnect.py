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


def test_a_busy_server_is_not_a_lost_one(forest_log, browser, tmp_path):  # noqa: F811
    """The alive ask goes unanswered while viser's socket stays open (a server too busy to
    answer in time, as on a loaded machine): one miss changes nothing, a run of them shows the
    banner, and when the same server answers again the banner goes and the page is not reloaded
    (a reload sent the whole scene again to a server already slow, over and over)."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    app = _start(forest_log, tmp_path / "out")
    page = open_page(browser, app)
    answer, failures = app.page.respond, {"left": 0, "given": 0}

    def respond(request):  # the server's alive answer, failing the next ``left`` asks
        if failures["left"] > 0 and ALIVE_PATH in request.path:
            failures["left"] -= 1
            failures["given"] += 1
            return Response(503, "Service Unavailable", Headers({"Content-Length": "0"}), b"")
        return answer(request)

    def state() -> dict:
        return page.evaluate("() => window.__mapreviewConnection()")

    try:
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        until(lambda: state()["viserUp"] and state()["boot"] is not None, 120.0, "the page's first answer")
        app.page.respond = respond
        page.evaluate("() => { window.__sameDocument = true; }")
        failures["left"] = 1
        until(lambda: failures["given"] == 1 and state()["misses"] == 0, 120.0, "one failed ask, then an answer")
        assert _banner(page) == "", state()  # one miss, the socket open: no loss shown
        failures["left"] = 10**6
        until(lambda: "Connection to the review server lost" in _banner(page), 120.0, "the banner after a run of misses")
        failures["left"] = 0
        until(lambda: "lost" not in _banner(page), 120.0, "the banner to go once the server answers")
        page.wait_for_timeout(4000)  # longer than the page's reload delay (2.5 s)
        assert page.evaluate("() => window.__sameDocument === true"), "the page was reloaded"
        assert not state()["lost"]
        page.get_by_role("button", name="Next ▶").click()
        until(lambda: app.selected is not None, 120.0)
    finally:
        page.close()
        app.stop()
