"""Screenshots of the review app for the README, taken in headless Chromium (Playwright) on
``sample_logs/forest_loop.mcap``:

- ``docs/review_overview.png``: the 3D view with the legend, right after loading;
- ``docs/review_loop_evidence.png``: the most suspicious loop closure selected, its evidence;
- ``docs/review_manual_loop.png``: the Edit graph tab, a revisit aligned, ready for *Add loop*
  (the log reviewed with loop detection off, so that the revisits have no loop).

Usage: ``python -m bench.screenshots [--log LOG] [--out DIR]``. The processed logs are cached in
``bench/results/screenshots/`` (a re-run skips the processing).
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

from PIL import Image

from mapreview.config import Config

ROOT = Path(__file__).resolve().parents[1]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
]
VIEWPORT = {"width": 1280, "height": 800}
MAX_BYTES = 300_000


def _until(condition, timeout_s: float = 300.0, what: str = "the server") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _save(png: bytes, path: Path, width: int = 1100) -> None:
    """Downscale to ``width`` and quantize until the file is at most MAX_BYTES."""
    img = Image.open(io.BytesIO(png)).convert("RGB")
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    for colours in (256, 128, 64):
        buf = io.BytesIO()
        img.quantize(colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(buf, "PNG", optimize=True)
        if buf.tell() <= MAX_BYTES:
            break
    path.write_bytes(buf.getvalue())
    print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: {img.width}x{img.height}, {buf.tell() / 1000:.0f} kB")


def _dismiss_notifications(page) -> None:
    """Hide the toasts (viser's software-WebGL warning: true here, not for a user's GPU)."""
    page.add_style_tag(content=".mantine-Notifications-root, [class*='Notification'] { display: none !important; }")


def _settle(page, s: float = 3.0) -> None:
    """Let the software-WebGL canvas draw a few frames (screenshots only; nothing waits on it)."""
    page.wait_for_timeout(s * 1000)


def _app(log: Path, out: Path, config: Config):
    from mapreview.web.app import ReviewApp

    app = ReviewApp([log], config.with_overrides("web", port=0), out_dir=out).start()
    if not app.wait_ready(1800):
        raise RuntimeError(f"the log did not load: {app.error}")
    return app


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=ROOT / "sample_logs" / "forest_loop.mcap")
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cache = ROOT / "bench" / "results" / "screenshots"

    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True, timeout=60_000)
        try:
            # 1. overview and 2. loop evidence, default settings
            app = _app(args.log, cache / "default", Config())
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(180_000)
                page.goto(app.url)
                page.get_by_text("Reviewing").first.wait_for()
                _until(lambda: app.session.wait_idle(1), what="the solve")
                _dismiss_notifications(page)
                _settle(page)
                _save(page.screenshot(), args.out / "review_overview.png")

                page.set_viewport_size({"width": 1280, "height": 1560})  # the decision buttons and the evidence in one view
                page.get_by_role("button", name="Next ▶").click()
                _until(lambda: app.selected is not None, what="a loop selection")
                page.get_by_text(f"Loop #{app.selected}").first.wait_for()
                plot = page.locator(".js-plotly-plot").first
                plot.wait_for()
                plot.scroll_into_view_if_needed()
                _dismiss_notifications(page)
                _settle(page)
                _save(page.screenshot(), args.out / "review_loop_evidence.png", width=900)
                page.close()
            finally:
                app.stop()

            # 3. the manual-loop dialog, loop detection and landmarks off
            config = Config().with_overrides("backend", loop_min_separation_s=1e6, use_landmarks=False)
            app = _app(args.log, cache / "no_loops", config)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(180_000)
                page.goto(app.url)
                page.get_by_text("Reviewing").first.wait_for()
                page.get_by_role("tab", name="Edit graph").click()
                revisits = app.revisits()
                if not revisits:
                    raise RuntimeError("no revisit without a loop on this log")
                i, j, _ = next(((i, j, d) for i, j, d in revisits[:10] if app.align_pair(i, j).ok), revisits[0])
                app.align_pair(i, j)  # what the From/To fields and Align do, or a pick in the revisit list
                page.get_by_text(f"Keyframes {i} ↔ {j}").first.wait_for()
                page.set_viewport_size({"width": 1280, "height": 1000})  # the fit, the buttons and the evidence in one view
                page.locator(".js-plotly-plot").last.scroll_into_view_if_needed()
                page.mouse.move(5, 5)  # away from the plot's toolbar
                _dismiss_notifications(page)
                _settle(page)
                _save(page.screenshot(), args.out / "review_manual_loop.png")
                page.close()
            finally:
                app.stop()
        finally:
            browser.close()


if __name__ == "__main__":
    main()
