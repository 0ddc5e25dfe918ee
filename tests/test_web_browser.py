"""The review app in headless Chromium: process a sample log, reject a loop closure, see the
trajectory change in two browsers, restart and find the decision restored, download an export.

Bounded: one server run per phase, explicit timeouts; skipped when Chromium or the sample log
is missing.
"""

from __future__ import annotations

import http.server
import io
import re
import threading
import zipfile
from pathlib import Path

import numpy as np
from webtools import BROWSER_MARKS, RESULTS, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.types import Decision, LoopStatus

pytestmark = BROWSER_MARKS


def _app(log: Path, out: Path):
    from mapreview.web.app import ReviewApp

    return ReviewApp([log], Config().with_overrides("web", port=0), out_dir=out).start()


def _shown(page, loop_id: int, decision: str) -> re.Match:
    """Wait until the page says the decision is saved and the graph re-optimized after it."""
    pattern = re.compile(rf"Saved: loop #{loop_id} → {decision}[^\n]*\s+Re-optimized in [0-9.]+ s; the reviewed trajectory moved by up to ([0-9.]+) (mm|m)\b")
    found: list[re.Match] = []

    def check() -> bool:
        m = pattern.search(page.inner_text("body"))
        if m:
            found.append(m)
        return m is not None

    until(check, 180.0)
    return found[-1]


def _status(app, loop_id: int) -> str:
    s = app.session
    return str(s.solution.loop_status[s.index(loop_id)].value)


def test_review_in_the_browser(forest_log, browser, tmp_path):
    out = tmp_path / "review"
    app = _app(forest_log, out)
    try:
        page = open_page(browser, app)
        assert app.wait_ready(300), app.error
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        assert len(app.session.loops) > 0, "the sample log should have loop closures to review"
        dismiss_notifications(page)
        RESULTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(RESULTS / "review_main.png"))
        other = open_page(browser, app, small=True)  # a second reviewer on the same server
        other.get_by_text("Reviewing").first.wait_for(timeout=180_000)

        # The list is sorted most suspicious first: select the first.
        page.get_by_role("button", name="Next ▶").click()
        until(lambda: app.selected is not None)
        loop_id = app.selected
        page.get_by_text(f"Loop #{loop_id}").first.wait_for()
        if _status(app, loop_id) == LoopStatus.DROPPED.value:
            # Rejecting a closure the solver already drops changes nothing; accept it first.
            page.get_by_role("button", name="Accept").click()
            _shown(page, loop_id, "accepted")
            # deciding moves on to the next undecided loop; come back to this one
            until(lambda: app.selected != loop_id)
            app.select_loop(loop_id)
            page.get_by_text(f"Loop #{loop_id}").first.wait_for()
        assert _status(app, loop_id) in (LoopStatus.KEPT.value, LoopStatus.ACCEPTED.value)
        before = app.session.solution.poses.copy()

        page.get_by_role("button", name="Reject").click()
        shown = _shown(page, loop_id, "rejected")
        assert app.session.wait_idle(60)
        assert app.session.decision(loop_id) is Decision.REJECTED
        assert _status(app, loop_id) == LoopStatus.REJECTED.value
        moved = float(np.max(np.hypot(*(app.session.solution.poses[:, :2] - before[:, :2]).T)))
        print(f"rejecting loop #{loop_id} moved the trajectory by up to {moved:.4f} m")
        assert moved > 1e-5
        assert float(shown.group(1)) > 0
        # The other browser shows the decision too.
        other.get_by_text(re.compile(rf"loop #{loop_id}: rejected")).first.wait_for()
        until(lambda: "rejected 1" in other.inner_text("body").replace("\n", " "))

        dismiss_notifications(page)
        page.screenshot(path=str(RESULTS / "review_loop.png"))
        reviewed = app.session.solution.poses.copy()
        # the two pages of the stopped server would go on drawing (software WebGL) and polling
        page.close()
        other.close()
    finally:
        app.stop()

    # Restart on the same log and output folder: the decision and the state come back.
    app = _app(forest_log, out)
    try:
        page = open_page(browser, app)
        assert app.wait_ready(300), app.error
        assert app.session.decision(loop_id) is Decision.REJECTED
        assert np.abs(app.session.solution.poses - reviewed).max() < 0.05
        page.get_by_text(re.compile(rf"loop #{loop_id}: rejected")).first.wait_for(timeout=180_000)

        # Export of the reviewed state, downloaded through the page and read back.
        page.get_by_role("tab", name="Export").click()
        with page.expect_download(timeout=600_000) as dl:  # the export runs the map build; slow on a loaded machine
            page.get_by_role("button", name="Download reviewed map (.zip)").click()
        data = Path(dl.value.path()).read_bytes()
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            names = set(zf.namelist())
            assert {"trees.csv", "loop_closures.csv", "trajectory_global.tum", "map.ply", "map.pgm", "map.yaml", "graph.g2o"} <= names
            tum = np.loadtxt(io.StringIO(zf.read("trajectory_global.tum").decode()), comments="#")
            loops_csv = zf.read("loop_closures.csv").decode().splitlines()
            assert zf.read("trees.csv").decode().splitlines()[0].startswith("id,x,y,radius,n_obs")
        poses = app.session.solution.poses
        assert tum.shape == (len(poses), 8)
        np.testing.assert_allclose(tum[:, 1:3], poses[:, :2], atol=1e-3)
        header = loops_csv[0].split(",")
        row = next(r.split(",") for r in loops_csv[1:] if r.split(",")[0] == str(loop_id))
        assert row[header.index("status")] == "rejected"
    finally:
        app.stop()


def test_token_and_origin_in_the_browser(browser, tmp_path):
    """A server that needs a token: the page without it is refused; with ``?token=`` the page
    loads and its WebSocket (which carries no query) gets in by the cookie; a page of another
    origin in the same browser cannot open the socket."""
    from mapreview.web.app import ReviewApp

    logs = tmp_path / "logs"
    logs.mkdir()
    app = ReviewApp([logs / "missing.mcap"], Config().with_overrides("web", port=0, token="browser-test-token"), out_dir=tmp_path / "out").start()
    context = browser.new_context(viewport={"width": 1000, "height": 700})
    try:
        app.wait_ready(60)
        page = context.new_page()
        page.set_default_timeout(120_000)
        plain = f"http://127.0.0.1:{app.port}/"
        resp = page.goto(plain)
        assert resp.status == 401 and "access token" in page.inner_text("body")
        page.goto(app.url)
        page.get_by_text("Cannot review this log").first.wait_for(timeout=180_000)  # GUI state arrived over the socket
        assert len(app.server.get_clients()) == 1
        refused = app.access.refused
        # Another origin's page (another port of this machine, so that Chromium's own
        # private-network rules let it try) attempts to drive the app from the same browser.
        evil_server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _EvilPage)
        threading.Thread(target=evil_server.serve_forever, daemon=True).start()
        evil = context.new_page()
        evil.goto(f"http://127.0.0.1:{evil_server.server_port}/")
        outcome = evil.evaluate(
            """([url, proto]) => new Promise(done => {
                const ws = new WebSocket(url, [proto]);
                ws.onopen = () => done("open");
                ws.onerror = () => done("refused");
                setTimeout(() => done("timeout"), 60000);
            })""",
            [f"ws://127.0.0.1:{app.port}/", f"viser-v{__import__('viser').__version__}"],
        )
        assert outcome == "refused"
        until(lambda: app.access.refused > refused)
        assert len(app.server.get_clients()) == 1
        evil_server.shutdown()
    finally:
        context.close()
        app.stop()


class _EvilPage(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        body = b"<html><body>another origin</body></html>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args) -> None:
        pass
