"""The HTML review report opens in headless Chromium with its images and tables rendered."""

from __future__ import annotations

from pathlib import Path

import pytest
from synthetic.maps import corrupt, make_world, with_poses

from mapreview.maps import export_maps

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
]

pytestmark = pytest.mark.browser


def test_report_renders_in_chromium(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed")
    world = make_world(seed=2, k=100, beams=361)
    fe, front = with_poses(world, corrupt(world.truth_poses, seed=4), "frontend")
    _, glob = with_poses(world, world.truth_poses, "global")
    (report,) = export_maps(
        tmp_path, flight=world.flight, frontend=fe, graph=world.graph,
        solutions={"frontend": front, "global": glob}, formats=["html"],
    )
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            requests: list[str] = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.as_uri())
            sizes = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.getBoundingClientRect().width])")
            best = page.locator("#quality td.best").all_inner_texts()
            header = page.locator("#quality thead th").all_inner_texts()
            css_applied = page.evaluate("getComputedStyle(document.querySelector('header')).backgroundColor")
        finally:
            browser.close()
    assert len(sizes) == 2 and all(done and natural > 400 and shown > 200 for done, natural, shown in sizes)
    assert header == ["figure", "frontend", "global"]
    assert len(best) >= 4  # the best of each quality row is marked
    assert css_applied != "rgba(0, 0, 0, 0)"  # the embedded style sheet is in effect
    assert requests == [report.as_uri()]  # self-contained: nothing else is fetched
