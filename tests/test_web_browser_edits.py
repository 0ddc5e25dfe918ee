"""The review app's legend and manual loop in headless Chromium (one test: browsers are slow on
a loaded machine). On the sample forest log with loop detection and landmarks off, a revisit
is aligned and added from the page; screenshots of the overview with its legend and of the
manual-loop evidence go to bench/results/."""

from __future__ import annotations

from webtools import BROWSER_MARKS, RESULTS, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.types import Decision

pytestmark = BROWSER_MARKS


def test_legend_and_manual_loop_in_the_browser(forest_log, browser, tmp_path):
    from mapreview.web.app import ReviewApp

    cfg = Config().with_overrides("web", port=0).with_overrides("backend", loop_min_separation_s=1e6, use_landmarks=False)
    app = ReviewApp([forest_log], cfg, out_dir=tmp_path / "out").start()
    try:
        page = open_page(browser, app)
        assert app.wait_ready(900), app.error
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        body = page.inner_text("body")
        for label in ("front-end", "reviewed", "scans on reviewed", "trees", "timeline pose", "loop accepted"):
            assert label in body, label
        assert "No loop closures were found" in body  # the 0-loops panel says what to do
        RESULTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(RESULTS / "review_legend.png"))

        page.get_by_role("tab", name="Edit graph").click()
        s = app.session
        for i, j, _ in app.revisits()[:10]:
            a = app.align_pair(i, j)
            if a is not None and a.ok:
                break
        assert a is not None and a.ok
        page.locator("p:visible", has_text=f"Keyframes {a.i} ↔ {a.j}").first.wait_for()
        page.get_by_role("button", name="Add loop").click()
        until(lambda: len(s.manual) == 1)
        (loop_id,) = s.manual
        assert s.decision(loop_id) is Decision.ACCEPTED
        page.locator("p:visible", has_text="added and accepted").first.wait_for()
        assert s.wait_idle(300)
        page.screenshot(path=str(RESULTS / "review_manual_loop.png"))
        page.get_by_role("tab", name="Review").click()
        until(lambda: "loop accepted 1" in page.inner_text("body"))
    finally:
        app.stop()
