"""Merging two trees in headless Chromium: on the sample forest log reviewed with loop
detection off (each pass over a tree is a landmark of its own), the reviewer picks a tree in
the Trees tab, picks its duplicate under "Merge with tree" and presses "Merge trees"; the page
acknowledges, the inventory loses a row and the tree lists both landmarks."""

from __future__ import annotations

import re

from webtools import BROWSER_MARKS, RESULTS, dismiss_notifications, open_page, until

from mapreview.config import Config

pytestmark = BROWSER_MARKS


def _pick(page, label: str, option: str) -> None:
    """Choose ``option`` in the page's dropdown ``label``."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_merge_two_trees_in_the_browser(forest_log, browser, tmp_path):
    from test_web_trees import _duplicate

    from mapreview.web.app import ReviewApp

    cfg = Config().with_overrides("web", port=0).with_overrides("backend", loop_min_separation_s=1e6)
    app = ReviewApp([forest_log], cfg, out_dir=tmp_path / "out").start()
    try:
        page = open_page(browser, app)
        assert app.wait_ready(900), app.error
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        until(lambda: app.trees.inventory is not None)
        n0 = len(app.trees.inventory)
        row_a, row_b, _ = _duplicate(app)
        lms = sorted(app.tree_landmarks(row_a).tolist() + app.tree_landmarks(row_b).tolist())

        page.get_by_role("tab", name="Trees").click()
        (view,) = [v for k, v in app.trees.views.items() if k is not None]
        _pick(page, "Tree", app.trees.label(row_a))
        page.locator("p:visible", has_text=f"Tree {row_a}").first.wait_for()
        until(lambda: any(o.startswith(f"tree {row_b} ") for o in view.merge_with.options))
        _pick(page, "Merge with tree", next(o for o in view.merge_with.options if o.startswith(f"tree {row_b} ")))
        page.get_by_role("button", name="Merge trees").click()
        pattern = re.compile(rf"Saved: trees {row_a} and {row_b} merged[^\n]*\s+Re-optimized in [0-9.]+ s")
        until(lambda: pattern.search(page.inner_text("body")) is not None, 300.0, what="the acknowledgement in the page")
        until(lambda: len(app.trees.inventory) == n0 - 1, 300.0, what="the inventory after the merge")
        row = app.trees.row(lms[0])
        assert sorted(app.tree_landmarks(row).tolist()) == lms
        # the panel shows the merged tree, with both landmarks to split off
        until(lambda: f"graph landmark {', '.join(map(str, app.tree_landmarks(row)))})" in page.inner_text("body"), 300.0, what="the merged tree in the page")
        RESULTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(RESULTS / "review_tree_merge.png"))
        print(f"in the page: trees {row_a} + {row_b} merged into tree {row} (landmarks {lms}); rows {n0} -> {len(app.trees.inventory)}")
    finally:
        app.stop()
