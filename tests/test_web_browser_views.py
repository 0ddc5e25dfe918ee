"""Two reviewers in headless Chromium on one server: each hides or shows layers and colours
the scans in their own browser only, each selects their own loop, and a decision made in one
shows in both; keys (n, u) press the buttons of the browser they are typed in. What the canvas shows is compared, not only the server's state: hiding every
layer in A changes A's picture and leaves B's as it was."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from PIL import Image
from webtools import CHROMIUM, CHROMIUM_ARGS, RESULTS, dismiss_notifications, open_page, until

from mapreview.config import Config
from mapreview.types import Decision
from mapreview.web.scene import LAYERS

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's Chromium is not installed at /usr/bin/chromium (apt-get install chromium)"),
]


def _canvas(page) -> np.ndarray:
    """The 3D view's pixels (the canvas element), as an RGB array."""
    box = None
    while box is None:  # the canvas may be re-created while the scene loads: take its area of the page
        box = page.locator("canvas").first.bounding_box()
    png = page.screenshot(clip=box, timeout=300_000)  # a frame of two software-WebGL pages can take minutes on a loaded machine
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels that differ by more than a little (anti-aliasing noise aside)."""
    return float(np.mean(np.abs(a - b).max(axis=2) > 24))


def _settle(page, app) -> np.ndarray:
    """The canvas once two shots in a row agree (the renderer finished the scene)."""
    prev = _canvas(page)
    for _ in range(20):
        page.wait_for_timeout(1500)
        cur = _canvas(page)
        if _changed(prev, cur) < 0.002:
            return cur
        prev = cur
    return prev


def test_two_reviewers_own_layers_and_selection_shared_decisions(forest_log, browser, tmp_path):  # noqa: F811
    from mapreview.web.app import ReviewApp

    app = ReviewApp([forest_log], Config().with_overrides("web", port=0), out_dir=tmp_path / "out").start()
    with contextlib.ExitStack() as stack:
        stack.callback(app.stop)
        assert app.wait_ready(900), app.error
        # each reviewer in a browser of their own (as two people are): two pages of one headless
        # Chromium share its one software-GPU process, where one page's frames starved the
        # other's for minutes on a loaded machine; small windows, since every frame is drawn on the CPU
        second = browser.browser_type.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True, timeout=60_000)
        stack.callback(second.close)
        pa, pb = open_page(browser, app, small=True), open_page(second, app, small=True)
        for p in (pa, pb):
            p.get_by_text("Reviewing").first.wait_for(timeout=180_000)
            dismiss_notifications(p)
        until(lambda: len(app._views) >= 3)  # the API's view and the two browsers'
        a_before, b_before = _settle(pa, app), _settle(pb, app)

        # A hides every layer and colours the scans by time; B keeps its defaults
        pa.get_by_role("tab", name="Layers").click()
        for label in LAYERS.values():
            box = pa.get_by_label(label, exact=True)
            if box.is_checked():
                box.uncheck()
        until(lambda: any(cid is not None and not any(v.visible.values()) for cid, v in app._views.items()))
        a_id = next(cid for cid, v in app._views.items() if cid is not None and not any(v.visible.values()))
        b_id = next(cid for cid in app._views if cid not in (None, a_id))
        va, vb = app._views[a_id], app._views[b_id]
        assert vb.visible["points/global"] and vb.visible["trees"]
        a_hidden, b_after = _settle(pa, app), _settle(pb, app)
        print(f"A hid every layer: {100 * _changed(a_before, a_hidden):.1f} % of A's canvas changed, {100 * _changed(b_before, b_after):.2f} % of B's")
        assert _changed(a_before, a_hidden) > 0.01
        assert _changed(b_before, b_after) < 0.005
        pb.get_by_role("tab", name="Layers").click()
        assert pb.get_by_label(LAYERS["points/global"], exact=True).is_checked()
        assert pb.get_by_label(LAYERS["trees"], exact=True).is_checked()

        pa.get_by_label(LAYERS["points/global"], exact=True).check()
        pa.get_by_label(LAYERS["traj/global"], exact=True).check()
        until(lambda: va.visible["points/global"])
        pa.get_by_label("Colour points by").click()
        pa.get_by_role("option", name="time").click()
        until(lambda: va.colour_by == "time" and "global" in va.clouds)
        assert vb.colour_by == "trajectory" and vb.clouds == {}
        RESULTS.mkdir(parents=True, exist_ok=True)
        pa.screenshot(path=str(RESULTS / "review_views_a.png"))
        pb.screenshot(path=str(RESULTS / "review_views_b.png"))

        # selections are each browser's own; a decision is everyone's
        for p in (pa, pb):
            p.get_by_role("tab", name="Review").click()
        pa.get_by_role("button", name="Next ▶").click()
        until(lambda: va.selected is not None)
        pb.get_by_role("button", name="Next ▶").click()
        pb.get_by_role("button", name="Next ▶").click()
        until(lambda: vb.selected is not None and vb.selected != va.selected)
        mine, theirs = va.selected, vb.selected
        pa.get_by_role("button", name="Reject").click()
        until(lambda: app.session.decision(mine) is Decision.REJECTED)
        assert app.session.wait_idle(300)
        pb.get_by_text(f"loop #{mine}: rejected").first.wait_for(timeout=180_000)  # B's history shows A's decision
        assert vb.selected == theirs  # and B's panel stayed on B's loop
        assert not va.visible["trees"] and vb.visible["trees"]

        # keys press the page's own buttons, in the browser that has them: n = Next ▶, u = Undo
        pb.keyboard.press("n")
        until(lambda: vb.selected not in (None, theirs))
        assert va.selected != mine or app.session.decision(mine) is Decision.REJECTED
        pa.keyboard.press("u")
        until(lambda: app.session.decision(mine) is Decision.UNDECIDED)
