"""What the review app adds to viser's page: a connection banner and keyboard keys.

viser's client reconnects by itself only while its tab has the focus (a tab in the background
shows a small red icon and waits), and it says nothing else: after a server restart a
reviewer's tab sat for minutes with no message. :data:`PAGE_SCRIPT` is a small script put at
the top of viser's ``index.html`` (:meth:`PageAdditions.rewrite`, applied by the access guard
of :mod:`mapreview.web.access` to every page it serves):

- it listens to viser's WebSocket worker (the page's ``Worker`` constructor is wrapped; the
  worker posts ``connected`` / ``closed``), so a lost connection shows at once as a banner
  "Connection lost — reconnecting…";
- it asks the server's ``/__mapreview/alive`` (:data:`ALIVE_PATH`) every few seconds, which answers the
  server's start id (:attr:`PageAdditions.boot_id`): a failed request also shows the banner
  (a connection that died without a close; while viser's socket is open, only three
  unanswered asks in a row do: a busy server can be slow to answer), and once the server
  answers again the page reloads unless viser has reconnected by itself (a restarted server's
  page state is the new server's either way) or its socket never closed and the server is
  the same one (it was busy: the banner goes, the page stays); a 401/403 says the restarted
  server wants another address (a new access token);
- a plot drawn at the wrong height (a figure that reached a hidden tab) is laid out again
  at its panel's aspect (the app puts it in the figure's ``layout.meta``);
- keys (outside text fields): ``a`` accept, ``r`` reject, ``n`` / ``p`` next / previous loop,
  ``u`` undo, ``y`` redo — they press the page's own buttons, so a key does exactly what the
  click does, for the browser that pressed it;
- plot clicks: viser (1.1.1) forwards no Plotly event, so the script listens to
  ``plotly_click`` on every plot whose figure names what its points are (``layout.meta.click``:
  ``time``, ``loop``, ``odom``) and asks the server's ``/__mapreview/plot-click``
  (:data:`CLICK_PATH`) with the point's x and the clicking browser's view token, which the app
  puts in that browser's own part of the Plots tab (an element ``data-mapreview-view``); the
  server hands it to :attr:`PageAdditions.on_plot_click` (:meth:`ReviewApp.plot_clicked`).
"""

from __future__ import annotations

import dataclasses
import gzip
import secrets
import threading
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qs, urlsplit

#: the path the page script polls; answered by the access guard with the server's start id
ALIVE_PATH = "/__mapreview/alive"
#: the path of a click on a plot's point: ``?view=<token>&plot=<kind>&x=<the point's x>``
CLICK_PATH = "/__mapreview/plot-click"

PAGE_SCRIPT = r"""
(() => {
  const ALIVE = "__ALIVE__", CLICK = "__CLICK__";
  const RELOAD_AFTER_MS = 2500;  // viser's own reconnect gets this long before the page reloads
  const MISSES_LOST = 3;  // unanswered asks in a row that make an open socket a lost connection
  let boot = null, lost = false, viserUp = false, backSince = 0, busy = false;
  const banner = document.createElement("div");
  banner.id = "mapreview-connection";
  banner.setAttribute("role", "alert");
  banner.style.cssText = "position:fixed;top:0;left:0;right:0;z-index:2147483647;padding:6px 12px;" +
    "font:600 14px system-ui,sans-serif;text-align:center;color:#fff;display:none;box-shadow:0 2px 6px rgba(0,0,0,.3)";
  function show(text, colour) {
    banner.textContent = text;
    banner.style.background = colour;
    banner.style.display = "block";
    if (!banner.isConnected && document.body) document.body.appendChild(banner);
  }
  function hide() { banner.style.display = "none"; }
  const attach = () => { if (!banner.isConnected) document.body.appendChild(banner); };
  if (document.body) attach(); else document.addEventListener("DOMContentLoaded", attach);
  function onLost() {
    if (!lost) { lost = true; backSince = 0; }
    show("Connection to the review server lost — reconnecting… (every decision made so far is saved)", "#c92a2a");
  }
  function onViserUp() {
    viserUp = true;
    if (lost) { lost = false; show("Reconnected to the review server.", "#2b8a3e"); setTimeout(() => { if (!lost) hide(); }, 3000); }
  }
  // viser's WebSocket lives in a Worker: its "connected" / "closed" messages say when it changes
  const RealWorker = window.Worker;
  if (RealWorker) {
    const Wrapped = function (...args) {
      const w = new RealWorker(...args);
      w.addEventListener("message", (e) => {
        const t = e.data && e.data.type;
        if (t === "closed") { viserUp = false; onLost(); } else if (t === "connected") onViserUp();
      });
      return w;
    };
    Wrapped.prototype = RealWorker.prototype;
    window.Worker = Wrapped;
  }
  async function alive() {
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), 4000);
    try {
      const r = await fetch(ALIVE, { cache: "no-store", credentials: "same-origin", signal: ctl.signal });
      if (r.status === 401 || r.status === 403) return { refused: r.status };
      if (!r.ok) return null;
      return { boot: (await r.text()).trim() };
    } catch (e) { return null; } finally { clearTimeout(timer); }
  }
  let quietUntil = 0;  // after a refusal: ask every 10 s, not every second (each refusal is logged)
  let misses = 0;  // unanswered asks in a row: on a busy server one can take longer than its 4 s
  async function tick() {
    if (busy || Date.now() < quietUntil) return;
    busy = true;
    try {
      const res = await alive();
      if (res === null) {
        // viser's socket says when it closes; while it is open, only a run of misses is a loss
        if (!viserUp || ++misses >= MISSES_LOST) onLost();
        return;
      }
      misses = 0;
      if (res.refused) {
        lost = true;
        quietUntil = Date.now() + 10000;
        show("The review server is back but refuses this page (it was restarted with another access token): open the address it printed.", "#c92a2a");
        return;
      }
      if (boot === null) boot = res.boot;
      const restarted = res.boot !== boot;
      if (!lost && !restarted) return;
      if (!restarted && viserUp) {
        // the same server answers and its socket never closed: it was busy, not gone (a reload
        // here would re-send the whole scene to a server that is already slow)
        lost = false;
        show("Reconnected to the review server.", "#2b8a3e");
        setTimeout(() => { if (!lost) hide(); }, 3000);
        return;
      }
      // the server answers again: viser reconnects by itself when the tab has the focus; else reload
      if (!backSince) backSince = Date.now();
      if (viserUp && !lost) { boot = res.boot; return; }
      if (Date.now() - backSince > RELOAD_AFTER_MS) {
        show("The review server is back — reloading the page…", "#1971c2");
        location.reload();
      } else {
        show("The review server is back — resynchronizing…", "#1971c2");
      }
    } finally { busy = false; }
  }
  setInterval(() => tick(), 1000);
  tick();
  // what the script believes of the connection (read by the tests)
  window.__mapreviewConnection = () => ({ viserUp, lost, misses, boot });
  // a plot whose height is not its panel's aspect (layout.meta.aspect, set by the app): viser drew
  // a figure that arrived while its tab was hidden at Plotly's default height; lay it out again
  setInterval(() => {
    if (!window.Plotly) return;
    document.querySelectorAll(".js-plotly-plot").forEach((el) => {
      const fl = el._fullLayout, aspect = fl && fl.meta && fl.meta.aspect;
      if (!aspect || el.offsetParent === null) return;
      const w = el.getBoundingClientRect().width, want = Math.round(w * aspect);
      if (w > 0 && Math.abs(fl.height - want) > 2) window.Plotly.relayout(el, { width: w, height: want });
    });
  }, 1000);
  // plot clicks: a point of a plot whose figure says what its points are (layout.meta.click)
  // is sent to the server with this browser's view token, which selects it in this browser
  function plotClicked(el, ev) {
    const fl = el._fullLayout, kind = fl && fl.meta && fl.meta.click;
    const mark = document.querySelector("[data-mapreview-view]");
    if (!kind || !mark || !ev || !ev.points || !ev.points.length) return;
    const q = new URLSearchParams({ view: mark.getAttribute("data-mapreview-view"), plot: kind, x: String(ev.points[0].x) });
    fetch(CLICK + "?" + q.toString(), { cache: "no-store", credentials: "same-origin" }).catch(() => {});
  }
  setInterval(() => {
    document.querySelectorAll(".js-plotly-plot").forEach((el) => {
      if (!el.on || !el._ev) return;  // not drawn yet
      if (!el.__mapreviewClick) el.__mapreviewClick = (ev) => plotClicked(el, ev);
      if (!el._ev.listeners("plotly_click").includes(el.__mapreviewClick)) el.on("plotly_click", el.__mapreviewClick);
    });
  }, 500);
  // keyboard keys: press the page's own buttons (the browser's own panel)
  const KEYS = { a: ["Accept"], r: ["Reject"], n: ["Next ▶"], p: ["◀ Previous"], u: ["Undo"], y: ["Redo"] };
  document.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey || e.repeat) return;
    const el = e.target;
    if (el && (el.isContentEditable || /^(INPUT|TEXTAREA|SELECT)$/.test(el.tagName))) return;
    const names = KEYS[e.key];
    if (!names) return;
    const buttons = [...document.querySelectorAll("button")].filter((b) => b.offsetParent !== null && !b.disabled && names.includes(b.textContent.trim()));
    if (buttons.length) { e.preventDefault(); buttons[0].click(); }
  });
})();
"""


class PageAdditions:
    """The page script and the alive answer of one server (:attr:`boot_id`: new at each start)."""

    def __init__(self) -> None:
        self.boot_id = secrets.token_hex(8)
        self._script = ("<script>" + PAGE_SCRIPT.replace("__ALIVE__", ALIVE_PATH).replace("__CLICK__", CLICK_PATH) + "</script>").encode()
        self._pages: dict[tuple[bytes, bool], bytes] = {}  # (viser's page, gzipped) -> ours
        #: ``(view token, plot kind, x)`` of a click on a plot's point, called on a thread of its own
        self.on_plot_click: Callable[[str, str, str], None] | None = None

    def answers(self, request: Any) -> bool:
        return urlsplit(request.path).path in (ALIVE_PATH, CLICK_PATH)

    def respond(self, request: Any) -> Any:
        """The answer to one of the script's requests (:meth:`answers`): the start id, or a
        plot click handed to :attr:`on_plot_click` (204, at once: the app redraws after)."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        url = urlsplit(request.path)
        if url.path == CLICK_PATH:
            q = {k: v[0] for k, v in parse_qs(url.query).items()}
            callback = self.on_plot_click
            if callback is not None and {"view", "plot", "x"} <= set(q):
                threading.Thread(target=callback, args=(q["view"], q["plot"], q["x"]), name="plot-click", daemon=True).start()
            return Response(204, "No Content", Headers({"Content-Length": "0", "Cache-Control": "no-store"}), b"")
        body = self.boot_id.encode()
        return Response(200, "OK", Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body)), "Cache-Control": "no-store"}), body)

    def rewrite(self, request: Any, response: Any) -> Any:
        """viser's ``index.html`` with :data:`PAGE_SCRIPT` first in its head; other responses
        unchanged."""
        if response is None or response.status_code != 200 or not str(response.headers.get("Content-Type", "")).startswith("text/html"):
            return response
        if urlsplit(request.path).path not in ("/", "/index.html"):
            return response
        zipped = response.headers.get("Content-Encoding") == "gzip"
        key = (response.body, zipped)
        body = self._pages.get(key)
        if body is None:
            html = gzip.decompress(response.body) if zipped else response.body
            at = html.find(b"<head>")
            at = at + len(b"<head>") if at >= 0 else 0
            html = html[:at] + self._script + html[at:]
            body = gzip.compress(html, 6) if zipped else html
            self._pages = {key: body}
        for name, value in (("Content-Length", str(len(body))), ("Cache-Control", "no-store")):
            if name in response.headers:  # websockets' Headers appends on assignment
                del response.headers[name]
            response.headers[name] = value
        return dataclasses.replace(response, body=body)
