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
Writes bench/results/bench_review_browser.json and a screenshot after the last decision of each
drawing (bench/results/bench_review_browser_<drawing>.png).

    .venv/bin/python -m bench.bench_review_browser [LOG] [--drawing=single,chunks]

``--drawing`` lists how the scans are drawn, one review each, in this run: ``single`` (one cloud
per layer in the world frame, sent whole after every solve: the drawing before chunks),
``chunks`` (100 keyframes per chunk, each under a frame node that a solve moves; see
:data:`mapreview.web.scene.SCAN_CHUNK_KEYFRAMES`) or ``chunks:N``. Default: both, for a comparison on the same load.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

from mapreview.config import Config
from mapreview.web import scene
from tests.webtools import CHROMIUM, CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parents[1]

TARGET_S = 1.0
STEPS = 6
DEFAULT_CHUNK = scene.SCAN_CHUNK_KEYFRAMES or 100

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
      if (done.test(text)) { resolve([tSaved, performance.now() - t0, t0]); return true; }
      return false;
    };
    const obs = new MutationObserver(() => { if (check()) obs.disconnect(); });
    obs.observe(document.body, { subtree: true, childList: true, characterData: true });
    setTimeout(() => { obs.disconnect(); resolve([tSaved, -1, t0]); }, 120000);
  });
}
"""


#: resolve once the page's main thread has run no long task (≥ 50 ms) for 1.5 s (done loading
#: and drawing), or after timeoutMs; the ms waited
SETTLE = r"""
async (timeoutMs) => {
  if (!window.__mapreviewLongTasks) {
    window.__mapreviewLongTasks = [];
    new PerformanceObserver((list) => {
      for (const e of list.getEntries()) window.__mapreviewLongTasks.push(e.startTime + e.duration);
    }).observe({ type: "longtask", buffered: true });
  }
  const t0 = performance.now();
  await new Promise((resolve) => {
    const check = () => {
      const t = performance.now();
      const last = Math.max(0, ...window.__mapreviewLongTasks.slice(-20));
      if (t - Math.max(last, t0) >= 1500 || t - t0 > timeoutMs) resolve(); else setTimeout(check, 100);
    };
    check();
  });
  return performance.now() - t0;
}
"""


def _nbytes(value: object, depth: int = 0) -> int:
    """Payload bytes of a viser message: its arrays, bytes and strings (an estimate of what it weighs on the wire)."""
    import dataclasses

    import numpy as np

    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (bytes, str)):
        return len(value)
    if depth > 4:
        return 8
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(_nbytes(getattr(value, f.name), depth + 1) for f in dataclasses.fields(value))
    if isinstance(value, (list, tuple)):
        return sum(_nbytes(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return sum(_nbytes(v, depth + 1) for v in value.values())
    return 8


class MessageTap:
    """Every message the viser server queues (type, payload bytes) and every WebSocket frame it
    sends (bytes), with ``time.perf_counter()`` stamps: what a decision costs the page to receive."""

    def __init__(self) -> None:
        self.queued: list[tuple[float, str, int]] = []
        self.sent: list[tuple[float, int]] = []
        #: when the acknowledgement's two texts were queued: ``[(time, "saved" | "re-optimized")]``
        self.marks: list[tuple[float, str]] = []

    def install(self) -> None:
        from viser.infra import _async_message_buffer, _infra

        tap = self
        push = _async_message_buffer.AsyncMessageBuffer.push

        def counted_push(buffer: object, message: object) -> None:
            t = time.perf_counter()
            tap.queued.append((t, type(message).__name__, _nbytes(message)))
            content = str(getattr(message, "updates", "")) if type(message).__name__ == "GuiUpdateMessage" else ""
            if "Saved: loop" in content:
                tap.marks.append((t, "re-optimized" if "Re-optimized in" in content else "saved"))
            push(buffer, message)  # type: ignore[arg-type]

        _async_message_buffer.AsyncMessageBuffer.push = counted_push  # type: ignore[method-assign]
        producer = _infra._message_producer

        class _Counted:
            def __init__(self, websocket: object) -> None:
                self._ws = websocket

            async def send(self, data: bytes) -> None:
                tap.sent.append((time.perf_counter(), len(data)))
                await self._ws.send(data)  # type: ignore[attr-defined]

            def __getattr__(self, name: str) -> object:
                return getattr(self._ws, name)

        async def counted_producer(websocket: object, *args: object, **kwargs: object) -> None:
            await producer(_Counted(websocket), *args, **kwargs)  # type: ignore[arg-type]

        _infra._message_producer = counted_producer  # type: ignore[assignment]

    def wrap(self, obj: object, method: str, label: str) -> None:
        """Mark ``label`` when ``obj.method`` is called and ``label end`` when it returns."""
        inner = getattr(obj, method)

        def marked(*args: object, **kwargs: object) -> object:
            self.marks.append((time.perf_counter(), label))
            try:
                return inner(*args, **kwargs)
            finally:
                self.marks.append((time.perf_counter(), f"{label} end"))

        setattr(obj, method, marked)

    def first_mark(self, label: str, t0: float) -> float | None:
        """When the first ``label`` text after ``t0`` was queued."""
        return next((t for t, x in self.marks if x == label and t >= t0), None)

    def between(self, t0: float, t1: float) -> tuple[int, int, dict[str, tuple[int, int]]]:
        """Frames sent and their bytes in ``[t0, t1)``, and the queued messages by type: ``{type: (count, bytes)}``."""
        frames = [n for t, n in self.sent if t0 <= t < t1]
        by_type: dict[str, tuple[int, int]] = {}
        for t, name, n in self.queued:
            if t0 <= t < t1:
                c, b = by_type.get(name, (0, 0))
                by_type[name] = (c + 1, b + n)
        return len(frames), sum(frames), by_type


def _until(condition, timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("timed out waiting for the server")
        time.sleep(0.05)


def _page_clock(page) -> float:
    """``time.perf_counter()`` minus the page's ``performance.now()`` (s), from the quickest of three round trips."""
    best = (float("inf"), 0.0)
    for _ in range(3):
        a = time.perf_counter()
        now_ms = page.evaluate("performance.now()")
        b = time.perf_counter()
        best = min(best, (b - a, (a + b) / 2 - now_ms / 1000))
    return best[1]


def _settle(page, timeout_ms: float = 60_000) -> float:
    """Wait until the page's main thread has run no long task for 1.5 s (done loading and drawing); seconds waited."""
    return float(page.evaluate(SETTLE, timeout_ms)) / 1000


def run(log: Path, drawing: str, tap: MessageTap) -> dict | None:
    """One review of ``log`` in Chromium with the scans drawn as ``drawing`` ("single": one cloud
    per layer in the world frame, sent whole after each solve; "chunks" or "chunks:N": chunks of N
    keyframes under frame nodes, moved after each solve); its rows and figures, None on a failure."""
    from playwright.sync_api import sync_playwright

    from mapreview.web.app import ReviewApp

    scene.SCAN_CHUNK_KEYFRAMES = 0 if drawing == "single" else int(drawing.partition(":")[2] or DEFAULT_CHUNK)
    out = ROOT / "bench" / "results" / "bench_review_browser"
    for name in ("review.sqlite", "review.sqlite-wal", "review.sqlite-shm"):
        (out / name).unlink(missing_ok=True)
    load0 = os.getloadavg()[0]
    app = ReviewApp([log], Config().with_overrides("web", port=0), out_dir=out).start()
    rows = []
    try:
        if not app.wait_ready(1800):
            print(f"the log did not load: {app.error}", file=sys.stderr)
            return None
        s = app.session
        tap.wrap(s, "decide", "decided")  # the click reached the server and was saved
        tap.wrap(s._solver, "solve", "solve")  # the GTSAM solve: "solve" at its start, "solve end" at its end
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.set_default_timeout(180_000)
                t_open = time.perf_counter()
                page.goto(app.url)
                page.get_by_text("Reviewing").first.wait_for()
                t_reviewing = time.perf_counter() - t_open
                _until(lambda: len(app.server.get_clients()) == 1)
                client = next(iter(app.server.get_clients().values()))
                page.get_by_role("button", name="Next ▶").click()
                view = app._views[client.client_id]
                _until(lambda: view.selected is not None)
                for k in range(STEPS):
                    loop_id = view.selected
                    page.get_by_text(f"Loop #{loop_id}").first.wait_for()
                    settle_s = _settle(page, 60_000 if k == 0 else 20_000)
                    if k == 0:
                        t_settled = time.perf_counter() - t_open
                    button, decision = ("Reject", "rejected") if k % 2 == 0 else ("Accept", "accepted")
                    offset = _page_clock(page)
                    before = getattr(app, "last_redraw_s", None)
                    t_press = time.perf_counter()
                    got = page.evaluate(PRESS_AND_TIME, [loop_id, decision, button])
                    t_shown = time.perf_counter()
                    if got is None or got[1] < 0:
                        print(f"step {k}: the page did not show the re-optimization of loop #{loop_id} ({got})", file=sys.stderr)
                        return None
                    _until(lambda b=before: getattr(app, "last_redraw_s", None) is not b and s.up_to_date)
                    redraw = dict(app.last_redraw_s)
                    t_click = got[2] / 1000 + offset  # the click on the server's clock
                    marks = {x: tap.first_mark(x, t_press) for x in ("decided", "saved", "solve", "solve end", "re-optimized")}
                    at = {f"{x.replace(' ', '_')}_at_s": (t - t_click if t is not None else None) for x, t in marks.items()}
                    rows.append({"loop": loop_id, "decision": decision, "saved_s": got[0] / 1000, "visible_s": got[1] / 1000,
                                 "settle_s": settle_s, "solve_s": float(s.last_solve_s), "redraw_scene_s": redraw["scene"],
                                 "redraw_review_s": redraw["review"], "panels_after_s": redraw["panels"],
                                 **at})
                    _until(lambda lid=loop_id: view.selected != lid)  # moved on to the next undecided loop
                    page.wait_for_timeout(500)  # the plots and lists after the acknowledgement
                    frames, sent, by_type = tap.between(t_press, t_shown)
                    frames_after, sent_after, _ = tap.between(t_shown, time.perf_counter())
                    rows[-1].update({"frames": frames, "sent_bytes": sent, "sent_after_bytes": sent_after, "frames_after": frames_after,
                                     "queued": {k: list(v) for k, v in sorted(by_type.items(), key=lambda kv: -kv[1][1])}})
                page.wait_for_timeout(3000)
                page.screenshot(path=str(ROOT / "bench" / "results" / f"bench_review_browser_{drawing.replace(':', '')}.png"))
            finally:
                browser.close()
    finally:
        app.stop()
    vis = [r["visible_s"] for r in rows]
    return {"drawing": drawing, "chunk_keyframes": scene.SCAN_CHUNK_KEYFRAMES, "rows": rows, "median_visible_s": statistics.median(vis),
            "min_visible_s": min(vis), "worst_visible_s": max(vis), "reviewing_s": t_reviewing, "settled_s": t_settled,
            "load_average": [load0, os.getloadavg()[0]]}


def report(log: Path, res: dict) -> None:
    rows = res["rows"]
    print(f"\n## {log.name}, scans drawn as {res['drawing']!r}: {STEPS} decisions pressed in headless Chromium (software WebGL); "
          f"'Reviewing' shown {res['reviewing_s']:.1f} s after opening the page, the page settled (no long task for 1.5 s, "
          f"or 60 s) {res['settled_s']:.1f} s after; load average {res['load_average'][0]:.1f} → {res['load_average'][1]:.1f} on {os.cpu_count()} cores")

    def at(r: dict, key: str) -> str:
        return f"{r[key]:.2f}" if r.get(key) is not None else "–"

    print("| decision | click → saved shown | click → re-optimized shown | solve (baseline) | 3D redraw | panel redraw | shown / solve |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| loop #{r['loop']} {r['decision']} | {r['saved_s']:.2f} s | {r['visible_s']:.2f} s | {r['solve_s']:.2f} s | "
              f"{r['redraw_scene_s']:.2f} s | {r['redraw_review_s']:.2f} s | {r['visible_s'] / max(r['solve_s'], 1e-3):.1f}× |")
    print("On the server's clock, seconds after the click (page settled before it, s): the click saved, 'Saved' queued, "
          "the solve's start and end, 'Re-optimized' queued, and the page's share (shown − queued)")
    print("| decision | settle | saved | 'Saved' queued | solve starts | solve ends | 'Re-optimized' queued | page's share |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        q = r.get("re-optimized_at_s")
        print(f"| loop #{r['loop']} | {r['settle_s']:.1f} | {at(r, 'decided_at_s')} | {at(r, 'saved_at_s')} | {at(r, 'solve_at_s')} | "
              f"{at(r, 'solve_end_at_s')} | {at(r, 're-optimized_at_s')} | {r['visible_s'] - q:.2f} |" if q is not None else f"| loop #{r['loop']} | (no mark) |")
    print("| decision | frames, MB until shown | frames, MB after | largest queued messages until shown (count, kB) |")
    print("| --- | ---: | ---: | --- |")
    for r in rows:
        top = ", ".join(f"{k} {c}× {b / 1e3:.0f}" for k, (c, b) in list(r["queued"].items())[:4])
        print(f"| loop #{r['loop']} | {r['frames']}, {r['sent_bytes'] / 1e6:.2f} | {r['frames_after']}, {r['sent_after_bytes'] / 1e6:.2f} | {top} |")
    med, lo, worst = res["median_visible_s"], res["min_visible_s"], res["worst_visible_s"]
    print(f"click → re-optimized shown: median {med:.2f} s, range {lo:.2f}–{worst:.2f} s (target ≤ {TARGET_S:.1f} s: "
          f"{'met' if worst <= TARGET_S else 'median met, worst not' if med <= TARGET_S else 'NOT met'})")


def main(argv: list[str]) -> int:
    args = [a for a in argv[1:] if not a.startswith("--")]
    opts = dict(a[2:].partition("=")[::2] for a in argv[1:] if a.startswith("--"))
    log = Path(args[0]) if args else ROOT / "sample_logs" / "forest_loop.mcap"
    if not log.exists():
        print(f"{log}: no such log; make it with `mapreview simulate --out {log}`", file=sys.stderr)
        return 1
    tap = MessageTap()
    tap.install()
    results = []
    for drawing in (opts.get("drawing") or "single,chunks").split(","):
        res = run(log, drawing, tap)
        if res is None:
            return 1
        report(log, res)
        results.append(res)
    if len(results) > 1:
        print("\nThe first decision (the page may still be drawing the loaded scene in software WebGL) apart; medians and ranges of the next ones:")
        print("\n| scans drawn as | first decision: re-optimized shown | next: saved shown | next: re-optimized shown, median | range | solve | 3D redraw | page's share | MB sent per decision |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for res in results:
            rows = res["rows"][1:]
            vis = [r["visible_s"] for r in rows]
            share = [r["visible_s"] - r["re-optimized_at_s"] for r in rows if r.get("re-optimized_at_s") is not None]

            def med(key: str, rows: list = rows) -> float:
                return statistics.median(r[key] for r in rows)

            print(f"| {res['drawing']} | {res['rows'][0]['visible_s']:.2f} s | {med('saved_s'):.2f} s | {statistics.median(vis):.2f} s | {min(vis):.2f}–{max(vis):.2f} s | "
                  f"{med('solve_s'):.2f} s | {med('redraw_scene_s'):.2f} s | {statistics.median(share):.2f} s | {med('sent_bytes') / 1e6:.2f} |")
        print("\nAll decisions:")
        print("\n| scans drawn as | click → saved shown (median) | click → re-optimized shown: median | range | solve (median) | 3D redraw (median) | MB sent per decision (median) |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        for res in results:
            rows = res["rows"]

            def med(key: str, rows: list = rows) -> float:
                return statistics.median(r[key] for r in rows)

            print(f"| {res['drawing']} | {med('saved_s'):.2f} s | {res['median_visible_s']:.2f} s | {res['min_visible_s']:.2f}–{res['worst_visible_s']:.2f} s | "
                  f"{med('solve_s'):.2f} s | {med('redraw_scene_s'):.2f} s | {med('sent_bytes') / 1e6:.2f} |")
    (ROOT / "bench" / "results").mkdir(parents=True, exist_ok=True)
    (ROOT / "bench" / "results" / "bench_review_browser.json").write_text(json.dumps(
        {"log": log.name, "target_s": TARGET_S, "runs": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
