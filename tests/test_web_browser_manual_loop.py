"""A loop closure the detector missed, added through the Edit graph tab in headless Chromium:
type the two keyframes, press *Align*, then *Add loop*; the reviewed trajectory gets closer to
the truth.

The sample forest log is reviewed with loop detection and tree landmarks off (as in
tests/test_web_review_edits.py), so its revisits have no loop closure and the global solution
is the front-end's drift.
"""

from __future__ import annotations

import numpy as np
import pytest
from webtools import BROWSER_MARKS, CHROMIUM, CHROMIUM_ARGS, dismiss_notifications, until

from mapreview.config import Config
from mapreview.types import Decision

pytestmark = BROWSER_MARKS


def _ate(app) -> float:
    """RMS distance of the reviewed trajectory to the (first-keyframe anchored) truth."""
    p = app.session.solution.poses
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - app._truth[:, :2]) ** 2, axis=1))))


def test_add_a_missed_loop_in_the_browser(sample_logs, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    from mapreview.web.app import ReviewApp

    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing (make it with `mapreview simulate --out {log}`)")
    config = (Config().with_overrides("web", port=0)
              .with_overrides("backend", loop_min_separation_s=1e6, use_landmarks=False))
    app = ReviewApp([log], config, out_dir=tmp_path / "out").start()
    try:
        assert app.wait_ready(900), app.error
        s = app.session
        assert len(s.loops) == 0 and s.wait_idle(300)
        before = _ate(app)
        # a revisit whose trees match (found on the server; the browser then does it by hand)
        pair = next(((i, j) for i, j, _ in app.revisits()[:10] if app.align_pair(i, j).ok), None)
        assert pair is not None, "the figure-eight passes a place twice with matching trees"
        app.edit.pending = None
        app.edit.add_loop.disabled = True
        i, j = pair
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.set_default_timeout(180_000)
                page.goto(app.url)
                page.get_by_text("Reviewing").first.wait_for()
                dismiss_notifications(page)
                page.get_by_role("tab", name="Edit graph").click()
                page.get_by_label("From keyframe").fill(str(j))  # the app sorts the pair
                page.get_by_label("To keyframe").fill(str(i))
                until(lambda: (int(app.edit.add_from.value), int(app.edit.add_to.value)) == (j, i))
                page.get_by_role("button", name="Align").click()
                page.locator("p:visible", has_text=f"Keyframes {i} ↔ {j}").first.wait_for()
                add = page.get_by_role("button", name="Add loop")
                until(lambda: add.is_enabled())
                add.click()
                page.locator("p:visible", has_text="added and accepted").first.wait_for()
                until(lambda: len(s.loops) == 1)
                assert s.wait_idle(300)
            finally:
                browser.close()
        (added,) = s.manual
        after = _ate(app)
        print(f"loop #{added} added in the browser (kf {i} ↔ {j}): ATE to truth {before:.3f} m -> {after:.3f} m")
        assert s.decision(added) is Decision.ACCEPTED
        assert s.solution.loop_status[s.index(added)] == "accepted"
        assert after < before
    finally:
        app.stop()
