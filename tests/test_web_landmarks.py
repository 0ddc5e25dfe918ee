"""The review app shows the never-worse warning with its evidence, the landmarks left out with
their reason, lets the reviewer reject or restore a landmark, and exports the map on the
front-end trajectory when asked. On datmo_parallel (real) with the landmark tests off, so that
the moving car drags the map. Skipped without Chromium or the real logs."""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import numpy as np
from webtools import BROWSER_MARKS, RESULTS, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.types import Decision

pytestmark = BROWSER_MARKS


def test_warning_evidence_and_landmark_decisions_in_the_browser(real_data, browser, tmp_path):
    from mapreview.web.app import ReviewApp

    cfg = Config().with_overrides("web", port=0).with_overrides("backend", landmark_gating=False, trust_fallback=False)
    app = ReviewApp([real_data / "datmo_parallel.bag"], cfg, out_dir=tmp_path / "review").start()
    try:
        page = open_page(browser, app)
        assert app.wait_ready(300), app.error
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        # the pipeline's warning, with the landmarks pulling most
        page.get_by_text(re.compile(r"Warning \(pipeline\)")).first.wait_for()
        body = page.inner_text("body")
        assert "worse than the front-end" in body and "Landmarks pulling most" in body
        worst = app.result.trust["warnings"][0]["evidence"]["landmarks"][0]["id"]
        RESULTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(RESULTS / "review_trust_warning.png"))

        # reject the landmark that pulls most, from the Trees tab
        page.get_by_role("tab", name="Trees").click()
        app.select_tree(worst)
        page.get_by_text("Landmark status:").first.wait_for()
        page.get_by_role("button", name="Reject landmark").click()
        until(lambda: app.session.landmark_decision(worst) is Decision.REJECTED)
        assert app.session.wait_idle(60)
        # the Trees tab's list says why (server side first, then in the page, the tab shown
        # again: a page that reconnected under load opens on its first tab)
        until(lambda: f"landmark {worst}: reviewer" in app.trees.landmarks.content, 300.0)
        page.get_by_role("tab", name="Trees").click()
        until(lambda: f"landmark {worst}: reviewer" in page.inner_text("body"), 300.0)
        assert app.session.solution.landmark_reason[worst] == "reviewer"
        page.screenshot(path=str(RESULTS / "review_landmarks.png"))

        # the reviewer checks the reviewed map against the front-end
        out = app.check_trust()
        page.get_by_role("tab", name="Review").click()
        page.get_by_text(re.compile(r"Map check \(reviewed\)|Warning \(reviewed\)")).first.wait_for()
        assert set(out) == {"trust", "warnings"}

        # export on the front-end trajectory
        page.get_by_role("tab", name="Export").click()
        zpath = app.export([], trajectory="front-end")
        with zipfile.ZipFile(zpath) as zf:
            tum = np.loadtxt(io.StringIO(zf.read("trajectory_global.tum").decode()), comments="#")
        np.testing.assert_allclose(tum[:, 1:3], app.result.solutions["frontend"].poses[:, :2], atol=1e-3)
        assert Path(zpath).is_file()
    finally:
        app.stop()
