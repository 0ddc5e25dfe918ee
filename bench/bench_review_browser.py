"""Click → visible update in a browser: a review decision timed in headless Chromium.

On the sample forest log (processing cached in ``bench/results/bench_review_browser/``, the
review database fresh each run) the page selects the most suspicious loop (Next ▶), then six
times presses Reject or Accept (alternately; each decision moves on to the next undecided loop).
Each press is timed inside the page (``performance.now()``, the button clicked by the page's own
script) until

* the acknowledgement "Saved: loop #N → …" is in the page, and
* "Re-optimized in …" follows it (the solve done and drawn),

and the server's shares of the same decision are read back: the warm GTSAM solve
(``ReviewSession.last_solve_s``, the baseline of this run) and the redraw of the 3D view and the
review panel (``ReviewApp.last_redraw_s``). Target: click → re-optimized visible ≤ 1 s.
Writes bench/results/bench_review_browser.json.

    .venv/bin/python -m bench.bench_review_browser [LOG]
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

from mapreview.config import Config
from tests.webtools import CHROMIUM, CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parents[1]

TARGET_S = 1.0
STEPS = 6

#: press a button and time, in the page, until the acknowledgement and then the re-optimization show
PRESS_AND_TIME = r"""
async ([loopId, decision, button]) => {
  const saved = new RegExp(`Saved: loop #${loopId} → ${decision}`);
  const done = new RegExp(`Saved: loop #${loopId} → ${decision}[^]*?Re-optimized in`);
  const b = [...document.querySelectorAll("button")].find((x) => x.textContent.trim() === button && x.offsetParent !== null && !x.disabled);
  if (!b) return null;
  const t0 = performance.now();
  let tSaved = -1;
  b.click();
  return await new Promise((resolve) => {
    const check = () => {
      const text = document.body.textContent;
      if (tSaved < 0 && saved.test(text)) tSaved = performance.now() - t0;
      if (done.test(text)) { resolve([tSaved, performance.now() - t0]); return true; }
      return false;
    };
    const obs = new MutationObserver(() => { if (check()) obs.disconnect(); });
    obs.observe(document.body, { subtree: true, childList: true, characterData: true });
    setTimeout(() => { obs.disconnect(); resolve([tSaved, -1]); }, 120000);
  });
}
"""


def _until(condition, timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("timed out waiting for the server")
        time.sleep(0.05)


def main(argv: list[str]) -> int:
    from playwright.sync_api import sync_playwright

    from mapreview.web.app import ReviewApp

    log = Path(argv[1]) if len(argv) > 1 else ROOT / "sample_logs" / "forest_loop.mcap"
    if not log.exists():
        print(f"{log}: no such log; make it with `mapreview simulate --out {log}`", file=sys.stderr)
        return 1
    out = ROOT / "bench" / "results" / "bench_review_browser"
    for name in ("review.sqlite", "review.sqlite-wal", "review.sqlite-shm"):
        (out / name).unlink(missing_ok=True)
    app = ReviewApp([log], Config().with_overrides("web", port=0), out_dir=out).start()
    rows = []
    try:
        if not app.wait_ready(1800):
            print(f"the log did not load: {app.error}", file=sys.stderr)
            return 1
        s = app.session
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.set_default_timeout(180_000)
                page.goto(app.url)
                page.get_by_text("Reviewing").first.wait_for()
                _until(lambda: len(app.server.get_clients()) == 1)
                client = next(iter(app.server.get_clients().values()))
                page.get_by_role("button", name="Next ▶").click()
                view = app._views[client.client_id]
                _until(lambda: view.selected is not None)
                for k in range(STEPS):
                    loop_id = view.selected
                    page.get_by_text(f"Loop #{loop_id}").first.wait_for()
                    button, decision = ("Reject", "rejected") if k % 2 == 0 else ("Accept", "accepted")
                    got = page.evaluate(PRESS_AND_TIME, [loop_id, decision, button])
                    if got is None or got[1] < 0:
                        print(f"step {k}: the page did not show the re-optimization of loop #{loop_id} ({got})", file=sys.stderr)
                        return 1
                    _until(lambda: getattr(app, "last_redraw_s", None) is not None and s.up_to_date)
                    redraw = dict(app.last_redraw_s)
                    rows.append({"loop": loop_id, "decision": decision, "saved_s": got[0] / 1000, "visible_s": got[1] / 1000,
                                 "solve_s": float(s.last_solve_s), "redraw_scene_s": redraw["scene"], "redraw_review_s": redraw["review"],
                                 "panels_after_s": redraw["panels"]})
                    _until(lambda lid=loop_id: view.selected != lid)  # moved on to the next undecided loop
                    page.wait_for_timeout(500)  # the plots and lists after the acknowledgement
            finally:
                browser.close()
    finally:
        app.stop()

    print(f"{log.name}: {STEPS} decisions pressed in headless Chromium (software WebGL)")
    print("| decision | click → saved shown | click → re-optimized shown | solve (baseline) | 3D redraw | panel redraw | shown / solve |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| loop #{r['loop']} {r['decision']} | {r['saved_s']:.2f} s | {r['visible_s']:.2f} s | {r['solve_s']:.2f} s | "
              f"{r['redraw_scene_s']:.2f} s | {r['redraw_review_s']:.2f} s | {r['visible_s'] / max(r['solve_s'], 1e-3):.1f}× |")
    med = statistics.median(r["visible_s"] for r in rows)
    worst = max(r["visible_s"] for r in rows)
    print(f"median click → re-optimized shown {med:.2f} s, worst {worst:.2f} s (target ≤ {TARGET_S:.1f} s: {'met' if worst <= TARGET_S else 'NOT met'})")
    (ROOT / "bench" / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "bench" / "results" / "bench_review_browser.json").write_text(json.dumps({"log": log.name, "rows": rows, "median_visible_s": med, "worst_visible_s": worst, "target_s": TARGET_S}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
