"""A review on a real recorded log in headless Chromium (datmo_parallel.bag: indoor, a second
car drives through the scene, motion-capture truth): from the page, reject the worst odometry
edge (Edit graph tab) and the landmark that fits its observations worst (Trees tab); the graph
re-optimizes after each, the reviewed trajectory stays closer to the truth than the front-end's,
and both decisions are in review.sqlite and back in the page after a restart."""

from __future__ import annotations

import json
import re
import sqlite3

import numpy as np
import pytest
from webtools import CHROMIUM, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.review.store import link_key, odometry_key
from mapreview.types import Decision

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's Chromium is not installed at /usr/bin/chromium (apt-get install chromium)"),
]


def _start(log, out):
    from mapreview.web.app import ReviewApp

    app = ReviewApp([log], Config().with_overrides("web", port=0), out_dir=out).start()
    assert app.wait_ready(900), app.error
    return app


def _ate(app, poses) -> float:
    """RMS distance to the motion-capture truth (anchored at the first keyframe)."""
    return float(np.sqrt(np.mean(np.sum((poses[:, :2] - app._truth[:, :2]) ** 2, axis=1))))


def _pick(page, label: str, option: str) -> None:
    """Choose ``option`` in the page's dropdown ``label``."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def _reoptimized(page, what: str) -> None:
    pattern = re.compile(rf"Saved: {re.escape(what)} → rejected[^\n]*\s+Re-optimized in [0-9.]+ s")
    until(lambda: pattern.search(page.inner_text("body")) is not None, 180.0)


def test_reject_an_odometry_edge_and_a_landmark_on_a_real_log(real_data, browser, tmp_path):  # noqa: F811
    log = real_data / "datmo_parallel.bag"
    if not log.exists():
        pytest.skip(f"{log} is missing (see {real_data / 'README.md'})")
    out = tmp_path / "out"
    app = _start(log, out)
    try:
        s, r = app.session, app.result
        assert app._truth is not None, "datmo_parallel carries motion-capture truth"
        frontend_ate, start_ate = _ate(app, r.solutions["frontend"].poses), _ate(app, s.solution.poses)
        edge = app.worst_odometry()[0]
        kept = np.flatnonzero(np.asarray(s.solution.landmark_status, dtype=object) == "kept")
        assert len(kept), "some landmarks pass the tests on this log"
        landmark = int(kept[np.argmax(np.asarray(s.solution.landmark_cost, float)[kept])])  # fits worst
        row = int(app._row_of[landmark])
        assert list(app.tree_landmarks(row)) == [landmark]

        page = open_page(browser, app)
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        # the long review path is shortened to the panel's width, the full path in its tooltip
        path = page.locator("code.mapreview-path").first
        assert path.get_attribute("title") == str(out / "review.sqlite")
        assert path.inner_text().startswith("…") and path.inner_text().endswith("/out/review.sqlite")
        fits = page.evaluate("""() => { const c = document.querySelector('code.mapreview-path');
            const panel = c.closest('.mantine-Paper-root') || c.parentElement.parentElement;
            return c.getBoundingClientRect().right <= panel.getBoundingClientRect().right + 1 && c.scrollWidth <= c.clientWidth + 1; }""")
        assert fits

        # an alignment drawn while the Edit graph tab is hidden: its plot has the panel's size once shown
        app.align_pair(0, min(12, len(r.frontend) - 1))
        page.get_by_role("tab", name="Edit graph").click()
        plot = page.locator(".js-plotly-plot:visible").first
        plot.wait_for()
        until(lambda: (b := plot.bounding_box()) is not None and 0.8 < b["height"] / b["width"] < 0.9, 60.0)  # the panel's aspect, 0.85
        before = s.solution.poses.copy()
        _pick(page, "Odometry edge", app.edit.odom_label(edge))
        page.get_by_role("button", name="Reject edge").click()
        _reoptimized(page, f"odometry edge {edge}")
        assert s.wait_idle(300) and s.odometry_decision(edge) is Decision.REJECTED
        moved_edge = float(np.max(np.hypot(*(s.solution.poses[:, :2] - before[:, :2]).T)))

        page.get_by_role("tab", name="Trees").click()
        before = s.solution.poses.copy()
        _pick(page, "Tree", app._tree_label(row))
        page.locator("p:visible", has_text=f"graph landmark {landmark})").first.wait_for()
        page.get_by_role("button", name="Reject landmark").click()
        _reoptimized(page, f"landmark {landmark}")
        assert s.wait_idle(300) and s.landmark_decision(landmark) is Decision.REJECTED
        assert s.solution.landmark_status[landmark] == "rejected"
        moved_lm = float(np.max(np.hypot(*(s.solution.poses[:, :2] - before[:, :2]).T)))
        reviewed = s.solution.poses.copy()
        after_ate = _ate(app, reviewed)
        print(f"datmo_parallel: odometry edge {edge} rejected (trajectory moved up to {moved_edge:.3f} m), "
              f"landmark {landmark} rejected (moved up to {moved_lm:.3f} m); ATE to truth: front-end {frontend_ate:.3f} m, "
              f"reviewed {start_ate:.3f} m -> {after_ate:.3f} m")
        assert moved_edge > 0 and moved_lm > 0
        assert after_ate < frontend_ate
        page.close()
    finally:
        app.stop()

    # the decisions are in the review database (one row each), keyed by the log's stamps
    fe = r.frontend
    e_from, e_to = int(r.graph.odom_from[edge]), int(r.graph.odom_to[edge])
    with sqlite3.connect(f"file:{out / 'review.sqlite'}?mode=ro", uri=True) as db:
        rows = {(int(a), int(b)): d for a, b, d in db.execute("SELECT stamp_i_ns, stamp_j_ns, decision FROM decisions")}
        single = {link_key(int(i)) for i, m in db.execute("SELECT id, members FROM landmark_links") if len(json.loads(m)) == 1}
    assert rows.get(odometry_key(int(fe.stamp_ns[e_from]), int(fe.stamp_ns[e_to]))) == "rejected", rows
    assert [d for k, d in rows.items() if k in single] == ["rejected"], rows

    app = _start(log, out)  # restart: restored, re-applied, shown
    try:
        s = app.session
        assert s.odometry_decision(edge) is Decision.REJECTED and s.landmark_decision(landmark) is Decision.REJECTED
        assert s.solution.landmark_status[landmark] == "rejected"
        assert np.abs(s.solution.poses - reviewed).max() < 0.05
        page = open_page(browser, app)
        page.get_by_text(f"odometry edge {edge}: rejected").first.wait_for(timeout=180_000)
        page.get_by_text(f"landmark {landmark}: rejected").first.wait_for(timeout=180_000)
        page.close()
    finally:
        app.stop()
