"""A click on a plot's point in headless Chromium selects it: the page script (mapreview.web.page)
listens to Plotly's ``plotly_click`` and asks the server with the browser's view token. Here:
the bar of the loop with the largest residual in the Plots tab selects that loop closure in
this browser's Review panel, and a point of the Δ plots moves this browser's timeline."""

from __future__ import annotations

import numpy as np
import pytest
from webtools import CHROMIUM, dismiss_notifications, open_page, until

from mapreview.config import Config

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's Chromium is not installed at /usr/bin/chromium (apt-get install chromium)"),
]


def _click_centre(page, locator) -> None:
    """Move to the element's centre and click there (Plotly reads the point under its drag layer)."""
    until(lambda: locator.bounding_box() is not None, 60.0, "the point on the page")
    locator.scroll_into_view_if_needed()  # the panel scrolls: the plots sit below its fold
    page.wait_for_timeout(500)
    box = locator.bounding_box()
    assert box is not None
    x, y = box["x"] + box["width"] / 2, box["y"] + max(box["height"] / 2, 1.0)
    page.mouse.move(x - 3, y)  # Plotly picks the point it hovers: move over it, then press
    page.wait_for_timeout(300)
    page.mouse.move(x, y)
    page.wait_for_timeout(800)
    page.mouse.click(x, y)


def test_clicking_a_plot_point_selects_it(forest_log, browser, tmp_path):  # noqa: F811
    from mapreview.web.app import ReviewApp

    app = ReviewApp([forest_log], Config().with_overrides("web", port=0), out_dir=tmp_path / "out").start()
    try:
        assert app.wait_ready(900), app.error
        page = open_page(browser, app)
        page.get_by_text("Reviewing").first.wait_for(timeout=180_000)
        dismiss_notifications(page)
        s = app.session

        def page_views() -> list:
            return [v for v in app._views.values() if v.client is not None]

        until(lambda: page_views(), 120.0, "the page's view")
        ids = [lp.id for lp in s.loops]
        k = int(np.argmax(np.nan_to_num(s.solution.loop_residual[: len(ids)])))
        page.get_by_role("tab", name="Plots").click()
        loops_plot = page.locator(".js-plotly-plot:visible").nth(1)
        loops_plot.wait_for(timeout=120_000)
        _click_centre(page, loops_plot.locator("g.trace.bars g.point").nth(k))
        until(lambda: any(v.selected == ids[k] for v in page_views()), 120.0, f"loop #{ids[k]} selected from its bar")
        view = next(v for v in page_views() if v.selected == ids[k])
        page.locator("p:visible", has_text=f"Picked from the plot: loop closure #{ids[k]}").first.wait_for(timeout=60_000)
        assert view.g.loop.value.startswith(f"#{ids[k]} ")

        # a point of the Δ plots (the middle of the time axis): this browser's timeline goes there
        diff_plot = page.locator(".js-plotly-plot:visible").first
        _click_centre(page, diff_plot.locator(".nsewdrag").first)
        until(lambda: view.keyframe > 0, 120.0, "the timeline moved from the Δ plot")
        t = float(app.t_s[view.keyframe])
        assert 0.2 * app.t_s[-1] < t < 0.8 * app.t_s[-1], t  # near the middle of the flight
        print(f"plot clicks: loop #{ids[k]} from its bar, keyframe {view.keyframe} (t {t:.1f} s) from the Δ plot")
    finally:
        app.stop()
