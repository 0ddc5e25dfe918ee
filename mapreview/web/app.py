"""The review app: a viser server that processes a log and serves its review.

``serve(paths, config, out_dir)`` blocks until Ctrl-C; :class:`ReviewApp` is the same app with
``start()``/``stop()`` for tests and notebooks. The app is thin: the pipeline
(:func:`mapreview.pipeline.run`) computes, the review session
(:class:`mapreview.review.session.ReviewSession`) decides, persists and re-optimizes, and this
module only draws their values and forwards clicks. GUI state lives on the server, so every
browser connected to one server sees the same review; a decision made in one shows in all.

Access: :mod:`mapreview.web.access` checks Host, Origin and the token of every request before
viser sees it (README, Security); the Log tab opens logs below :attr:`ReviewApp.logs_root` only.

Threads: processing runs on a worker thread (the page shows each stage), re-optimization on the
session's worker; GUI callbacks only record a decision (one SQLite commit) and return.
"""

from __future__ import annotations

import html
import io
import logging
import re
import secrets
import socket
import threading
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import plotly.graph_objects as go

from mapreview.atomicio import atomic_path
from mapreview.campaign import load_campaign
from mapreview.config import Config
from mapreview.errors import MapReviewError, ServerError
from mapreview.geometry import compose, inverse, relative
from mapreview.lazy import lazy_module
from mapreview.maps import export_maps, tree_inventory
from mapreview.maps.metrics import truth_at
from mapreview.maps.project import laser_in_body, project_scans, scan_points_body
from mapreview.pipeline import PipelineResult, run, solutions_with, trust_report, write_outputs
from mapreview.review.manual import Alignment
from mapreview.review.session import ReviewSession
from mapreview.review.store import ReviewEvent, ReviewStore
from mapreview.types import Decision, LoopStatus, MapCloud, Solution, TreeInventory
from mapreview.web import plots
from mapreview.web.access import AccessPolicy, is_loopback, new_token, start_guarded
from mapreview.web.edit import EditPanel
from mapreview.web.page import PageAdditions
from mapreview.web.scene import (
    DEFAULT_POINT_SIZE,
    DEFAULT_VISIBLE,
    LAYERS,
    LayerCloud,
    MapScene,
    fly_to,
    ground_hit,
    layer_groups,
    legend_html,
    remove_node,
)
from mapreview.web.trees import TreesPanel
from mapreview.web.widgets import client_name, set_figure, set_value

if TYPE_CHECKING:
    import viser
    from viser._gui_handles import GuiProgressBarHandle  # (not exported by viser)
else:
    viser = lazy_module("viser")

log = logging.getLogger(__name__)

STAGE_LABELS = {"read": "reading the log", "frontend": "laser odometry (front-end)", "graph": "building the pose graph",
                "window": "sliding-window GraphSLAM", "global": "global GraphSLAM", "review": "restoring the review"}
#: extra export formats offered besides the output contract (see mapreview.maps.export_maps)
EXTRA_FORMATS = ("pcd", "geojson", "kitti", "las")
#: what the Log tab opens besides ROS2 bag folders
LOG_SUFFIXES = (".bag", ".mcap", ".db3")
#: the measuring tool's marks in a browser's scene (a colour no layer uses)
MEASURE_COLOUR = (0, 200, 255)
#: the Review panel's filters of the loop list (and of Next ▶ / ◀ Previous): name -> the
#: reviewer's decisions it keeps; "undecided" shows every loop once all are decided
LOOP_FILTERS: dict[str, tuple[Decision, ...]] = {
    "undecided": (Decision.UNDECIDED,),
    "all": (Decision.UNDECIDED, Decision.ACCEPTED, Decision.REJECTED),
    "accepted": (Decision.ACCEPTED,),
    "rejected": (Decision.REJECTED,),
}


def path_html(path: str | Path, max_chars: int = 44) -> str:
    """A path as a panel shows it: at most ``max_chars`` characters (the start elided, so the
    folder and file name stay: ``…/out/review.sqlite``), the full path as its tooltip, and never
    wider than the panel (a long path used to run off its edge)."""
    full = str(path)
    shown = full
    if len(full) > max_chars:
        tail = full[-(max_chars - 1):]
        cut = tail.find("/")
        shown = "…" + (tail[cut:] if 0 <= cut < max_chars // 2 else tail)
    style = "display:inline-block;max-width:100%;overflow:hidden;text-overflow:ellipsis;white-space:nowrap;vertical-align:bottom"
    return f"<code class='mapreview-path' title='{html.escape(full, quote=True)}' style='{style}'>{html.escape(shown)}</code>"


def default_out_dir(paths: Sequence[Path]) -> Path:
    first = Path(paths[0])
    return Path("out") / (first.stem if first.suffix else first.name)


def _default_logs_root(paths: Sequence[Path]) -> Path:
    """The folder of the served log (of a ROS2 bag folder: the folder holding it)."""
    return Path(paths[0]).resolve().parent if paths else Path.cwd().resolve()


def _campaign_of(paths: Sequence[Path]) -> tuple[Path | None, list[dict[str, Any]] | None]:
    """``(folder, rows in triage order)`` when ``paths`` is one campaign folder of
    ``mapreview batch`` (it holds ``campaign.json``), else ``(None, None)``."""
    if len(paths) != 1 or not Path(paths[0]).is_dir() or (Path(paths[0]) / "metadata.yaml").is_file():
        return None, None
    rows = load_campaign(paths[0])
    return (Path(paths[0]).resolve(), rows) if rows is not None else (None, None)


def _port_taken(host: str, port: int, reason: str = "address already in use") -> ServerError:
    return ServerError(f"cannot serve on {host}:{port}: {reason} — stop the program that uses it, or choose another port with --port N (--port 0 picks a free one)")


def _claim_port(host: str, port: int) -> int:
    """``port`` when it can be bound on ``host`` (a free one when 0); else ServerError.

    viser would silently move to the next free port; the reviewers' bookmarks and the printed
    address would then point at nothing, so a taken port is an error that names the flag."""
    try:
        family = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM)[0][0]
    except socket.gaierror as exc:
        raise ServerError(f"cannot serve on {host!r}: {exc.strerror} — give an address of this machine with --host (127.0.0.1 for this machine only)") from exc
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio binds: TIME_WAIT is no conflict
        try:
            s.bind((host, port))
        except OSError as exc:
            raise _port_taken(host, port, exc.strerror or str(exc)) from exc
        return int(s.getsockname()[1])


def start_banner(app: ReviewApp) -> str:
    """What the terminal says when the server is up: where, and how to get in."""
    web, access = app.config.web, app.access
    lines = [f"mapreview review app: {app.url}"]
    if access is not None and access.token:
        lines.append("  open this address (it carries the access token) — it is the password of this review; share it only with its reviewers")
    if web.host in ("0.0.0.0", "::", ""):
        lines.append(f"  listening on every interface of this machine, port {app.port}: reviewers use this machine's name or address instead of 127.0.0.1")
    if app.campaign is not None:
        lines.append(f"  campaign {app.campaign_dir}: {len(app.campaign)} flight(s); the Flights tab lists them, those that need a person first")
    lines.append(f"  logs folder for the Log tab: {app.logs_root}")
    lines.append("  Ctrl-C to stop (every decision is already saved)")
    return "\n".join(lines)


class _Gui:
    """The shared panel's widgets (every browser sees the same ones), made by
    :meth:`ReviewApp._build_gui`; the Trees tab's live in
    :class:`~mapreview.web.trees.TreesPanel`, the Edit graph tab's in :class:`~mapreview.web.edit.EditPanel`."""

    status: viser.GuiMarkdownHandle
    progress: GuiProgressBarHandle
    legend: viser.GuiHtmlHandle
    saved: viser.GuiMarkdownHandle
    trust: viser.GuiMarkdownHandle
    trust_check: viser.GuiButtonHandle
    summary: viser.GuiMarkdownHandle
    view_box: viser.GuiFolderHandle
    undoredo: viser.GuiButtonGroupHandle
    history: viser.GuiMarkdownHandle
    layers_box: viser.GuiFolderHandle
    top_view: viser.GuiButtonHandle
    time_box: viser.GuiFolderHandle
    plots_box: viser.GuiFolderHandle
    plot_diff: viser.GuiPlotlyHandle
    plot_loops: viser.GuiPlotlyHandle
    plot_odom: viser.GuiPlotlyHandle
    validation: viser.GuiMarkdownHandle
    export_traj: viser.GuiDropdownHandle[str]
    export: viser.GuiButtonHandle
    export_info: viser.GuiMarkdownHandle
    log_path: viser.GuiTextHandle
    open: viser.GuiButtonHandle
    log_info: viser.GuiMarkdownHandle
    flights_info: viser.GuiMarkdownHandle  # (the Flights tab: a campaign only)
    flight: viser.GuiDropdownHandle[str]
    open_flight: viser.GuiButtonHandle

    def __init__(self) -> None:
        self.built = False
        self.formats: dict[str, viser.GuiCheckboxHandle] = {}  # the Export tab's extra formats

    def buttons(self) -> tuple[viser.GuiButtonHandle, ...]:
        """The buttons that act on a loaded review (disabled while none is)."""
        return (self.export, self.trust_check) if self.built else ()


class _ViewGui:
    """One browser's own widgets (:meth:`ReviewApp._add_view`): its loop closure panel in the
    Review tab, its layers and measuring tool in the Layers tab."""

    filter: viser.GuiDropdownHandle[str]
    loop: viser.GuiDropdownHandle[str]
    nav: viser.GuiButtonGroupHandle
    accept: viser.GuiButtonHandle
    reject: viser.GuiButtonHandle
    reset: viser.GuiButtonHandle
    comment: viser.GuiTextHandle
    evidence: viser.GuiMarkdownHandle
    evidence_plot: viser.GuiPlotlyHandle
    measure: viser.GuiCheckboxHandle
    measure_info: viser.GuiMarkdownHandle
    colour_by: viser.GuiDropdownHandle[str]
    point_size: viser.GuiSliderHandle[float]
    time: viser.GuiSliderHandle[int]
    time_info: viser.GuiMarkdownHandle
    plot_mark: viser.GuiHtmlHandle
    plot_info: viser.GuiMarkdownHandle

    def __init__(self) -> None:
        self.show: dict[str, viser.GuiCheckboxHandle] = {}  # its layer toggles (LAYERS)

    def decision_buttons(self) -> tuple[viser.GuiButtonHandle, ...]:
        return (self.accept, self.reject, self.reset)


class ReviewApp:
    """The review app for one flight (``paths``: its log files).

    ``out_dir`` holds the pipeline cache, the review database (``review.sqlite`` unless
    ``config.review.db_path``) and the exports. ``start()`` binds ``config.web.host``/``port``
    (``port=0`` picks a free one, see :attr:`port`) and returns at once; processing runs in
    the background (see :attr:`state`, :meth:`wait_ready`).
    """

    def __init__(self, paths: Sequence[str | Path] | str | Path, config: Config | None = None, *, out_dir: str | Path | None = None, use_cache: bool = True) -> None:
        self.paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
        self.config = config or Config()
        self.out_dir = Path(out_dir) if out_dir is not None else default_out_dir(self.paths)
        self.use_cache = use_cache
        self.state = "idle"  # "processing", "ready" or "error"
        self.error: str | None = None
        self.result: PipelineResult | None = None
        self.session: ReviewSession | None = None
        self.store: ReviewStore | None = None
        self._views: dict[int | None, _View] = {None: _View(None)}  # per browser (None: the API's)
        self._active: int | None = None  # the view that selected last
        self.trees = TreesPanel(self)  # the Trees tab (mapreview.web.trees)
        self.server: viser.ViserServer | None = None
        self.scene: MapScene | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self.ui = _Gui()  # the shared panel's widgets
        self.edit = EditPanel(self)  # the Edit graph tab
        self._lock = threading.RLock()
        self._suspicion_order: list[int] = []
        self._syncing = False
        self._last_saved = ""
        self._moved_text = ""  # how far the last re-optimization moved the trajectory
        self._clouds: dict[str, MapCloud] = {}  # full-resolution clouds: frontend, window, reviewed
        # of the loaded log (see _load_scene): keyframe times, scans in the body frame, truth
        self.t_s = np.zeros(0)
        self.scans_body = np.zeros((0, 0, 2))
        self._scan_z = np.zeros(0)
        self._truth: np.ndarray | None = None
        self._T_map_truth = np.zeros(3)
        self._row_of = np.zeros(0, dtype=np.int64)  # tree row (of trees.csv) of each landmark
        self._trust_md = ""
        self._db_path = Path()
        #: seconds of the last redraw after a solve: the 3D view, the review panel, the rest
        self.last_redraw_s: dict[str, float] = {}
        self.last_export: Path | None = None
        self.access: AccessPolicy | None = None  # once started
        self.page: PageAdditions | None = None  # the page's script and alive answer once started
        self._view_lock = threading.RLock()  # one scene/panel redraw at a time (GUI callbacks run concurrently)
        self.campaign_dir, self.campaign = _campaign_of(self.paths)
        if self.campaign is not None:  # a campaign folder: open the flight that needs a person most
            first = next((r for r in self.campaign if r["status"] == "done"), None)
            if first is None:
                raise ServerError(f"{self.campaign_dir}: no flight of this campaign finished — see its index.html for the errors, fix them and run `mapreview batch` again")
            self.paths = [Path(p) for p in first["logs"]]
            self.out_dir = self.campaign_dir / first["flight"]
        self._initial = (list(self.paths), self.out_dir, self.config.review.db_path)
        root = self.config.web.logs_root
        self.logs_root = Path(root).resolve() if root else _default_logs_root(self.paths)

    # ---------------------------------------------------------------------------- lifecycle
    @property
    def port(self) -> int:
        return int(self.server.get_port()) if self.server is not None else int(self.config.web.port)

    @property
    def url(self) -> str:
        """The page's address, with ``?token=`` when the server needs its token."""
        host = self.config.web.host
        host = "127.0.0.1" if host in ("0.0.0.0", "", "::") else f"[{host}]" if ":" in host else host
        token = self.access.token if self.access is not None else None
        return f"http://{host}:{self.port}/" + (f"?token={token}" if token else "")

    @property
    def status_text(self) -> str:
        """The status line the page shows (markdown)."""
        return str(self.ui.status.content) if self.ui.built else ""

    @property
    def last_saved(self) -> str:
        """The acknowledgement of the last decision (the line under the legend)."""
        return self._last_saved

    def loaded(self) -> tuple[PipelineResult, ReviewSession, Solution]:
        """The loaded review's pipeline result, session and current solution;
        :class:`~mapreview.errors.MapReviewError` while none is loaded."""
        r, s = self.result, self.session
        sol = s.solution if s is not None else None
        if r is None or s is None or sol is None:
            raise MapReviewError("no review is loaded yet")
        return r, s, sol

    def _server(self) -> viser.ViserServer:
        if self.server is None:
            raise ServerError("the review server is not running")
        return self.server

    def start(self) -> ReviewApp:
        """Bind the server (:class:`~mapreview.errors.ServerError` when the port is taken),
        build the page and start processing."""
        web = self.config.web
        host = web.host
        port = _claim_port(host, int(web.port))
        # Off loopback a token is always required; on loopback only when one is given.
        token = web.token or (None if is_loopback(host) else new_token())
        self.access = AccessPolicy(host, port, token, web.allowed_origins or ())
        self.page = PageAdditions()  # the connection banner, keys and plot clicks (mapreview.web.page)
        self.page.on_plot_click = self._plot_click_request
        server = start_guarded(lambda: viser.ViserServer(host=host, port=port, label="mapreview", verbose=False), self.access, stop=lambda srv: srv.stop(), page=self.page)
        self.server = server
        if int(server.get_port()) != port:  # taken between the check and viser's bind
            server.stop()
            self.server = None
            raise _port_taken(host, port)
        server.scene.set_up_direction("+z")
        self._build_gui()
        self.open(self.paths)
        return self

    def stop(self) -> None:
        # The server first, so no GUI callback reaches a closed session; under the view lock,
        # so a redraw in progress finishes first and later ones see no server — but a log
        # being drawn holds it for seconds (projecting its scans): then stop without it.
        locked = self._view_lock.acquire(timeout=2.0)
        try:
            if self.server is not None:
                self.server.stop()
                self.server = None
        finally:
            if locked:
                self._view_lock.release()
        if self.session is not None:
            self.session.close()
        if self.store is not None:
            self.store.close()

    def wait_ready(self, timeout_s: float = 300.0) -> bool:
        """Block until processing finished (ready or error); True when ready."""
        self._ready.wait(timeout_s)
        return self.state == "ready"

    def open(self, paths: Sequence[Path]) -> None:
        """Process a(nother) log on a worker thread; the page shows progress and errors."""
        with self._lock:
            if self.state == "processing":
                return
            self.paths = [Path(p) for p in paths]
            self.out_dir, self._db_path = self.output_for(self.paths)
            self.state = "processing"
            self.error = None
            self._ready.clear()
            self._thread = threading.Thread(target=self._process, name="review-process", daemon=True)
            self._thread.start()

    def output_for(self, paths: Sequence[Path]) -> tuple[Path, Path]:
        """``(out_dir, review database)`` of a flight: the served one keeps its own (``--out``,
        ``--review-db``); another log opened from the Log tab gets ``<log name>/`` beside it, so
        each log's review lives in its own folder."""
        first_paths, first_out, first_db = self._initial
        flight = self._campaign_flight(paths)
        if flight is not None and self.campaign_dir is not None:  # a campaign's flight reviews in its own batch folder, with its cache
            out = self.campaign_dir / flight["flight"]
            return out, Path(first_db) if first_db and out == first_out else out / "review.sqlite"
        if [Path(p).resolve() for p in paths] == [p.resolve() for p in first_paths]:
            return first_out, Path(first_db) if first_db else first_out / "review.sqlite"
        out = first_out.parent / default_out_dir(paths).name
        return out, out / "review.sqlite"

    # ---------------------------------------------------------------------------- processing
    def _progress(self, stage: str, fraction: float) -> None:
        order = list(STAGE_LABELS)
        k = order.index(stage) if stage in order else 0
        total = (k + min(max(fraction, 0.0), 1.0)) / len(order)
        set_value(self.ui.progress, 100.0 * total)
        self.ui.progress.visible = True
        self.ui.status.content = f"**Processing** {', '.join(p.name for p in self.paths)}: step {k + 1}/{len(order)}, {STAGE_LABELS.get(stage, stage)}…"

    def _process(self) -> None:
        t0 = time.perf_counter()
        try:
            self._teardown_review()
            result = run(self.paths, self.config, progress=self._progress, use_cache=self.use_cache, cache_dir=self.out_dir / ".cache")
            self._progress("review", 0.0)
            db_path = self._db_path
            store = ReviewStore(db_path, log_names=[p.name for p in self.paths])
            session = ReviewSession(result.graph, result.solver, store, solution=result.solutions["global"])
            session.wait_idle(120.0)
            with self._lock:
                self.result, self.store, self.session = result, store, session
            with self._view_lock:
                self._load_scene()
            session.on_change(self._on_session_change)
            self.state = "ready"
            self.ui.progress.visible = False
            self.ui.status.content = f"**Reviewing** {', '.join(p.name for p in self.paths)} — {len(result.frontend)} keyframes, {result.flight.duration_s:.0f} s; decisions are saved to {path_html(db_path)}."
            restored = len(session.decisions)
            msg = f"{len(result.graph.loops)} loop closures, {restored} decision(s) restored from {db_path.name}" + (f", {len(session.unmatched)} stored decisions match no loop closure of this run" if session.unmatched else "")
            self._notify("Review ready", f"{msg} ({time.perf_counter() - t0:.1f} s).", color="green")
            log.info("review ready: %s", msg)
        except MapReviewError as exc:
            self._fail(str(exc))
        except Exception as exc:  # keep serving: the page shows what happened
            log.exception("processing failed")
            self._fail(f"internal error while processing: {type(exc).__name__}: {exc} (see the server log)")
        finally:
            self._ready.set()

    def _public(self, message: str) -> str:
        """An error message as every browser may see it: paths relative to the logs root,
        no bytes of the file."""
        message = message.replace(str(self.logs_root) + "/", "")
        return re.sub(r"""\(starts with b(['"]).*?(?<!\\)\1\)""", "(its first bytes are no known log header)", message)

    def _fail(self, message: str) -> None:
        log.error("%s", message)
        message = self._public(message)
        self.state = "error"
        self.error = message
        self.ui.progress.visible = False
        # a zero-width space after each / lets a long path wrap inside the panel
        wrapped = message.replace("/", "/\u200b")
        self.ui.status.content = f"**Cannot review this log.**\n\n{wrapped}\n\nOpen another log below (Log tab); the server keeps running."
        self._disable_actions()
        self._notify("Cannot review this log", message, color="red")

    def _disable_actions(self) -> None:
        self.trees.disable()
        for button in self.ui.buttons() + self.edit.buttons():
            button.disabled = True
        for view in list(self._views.values()):
            view.plotted = None
            if view.g is not None:
                for button in view.g.decision_buttons():
                    button.disabled = True

    def _teardown_review(self) -> None:
        self._disable_actions()
        with self._lock, self._view_lock:
            if self.session is not None:
                self.session.close()
            if self.store is not None:
                self.store.close()
            self.session = self.store = self.result = None
            self.selected = None
            if self.scene is not None:
                self.scene.clear()
            for view in list(self._views.values()):  # a browser's own clouds and timeline are of this log
                for cloud in view.clouds.values():
                    remove_node(cloud)
                for node in view.timeline.values():
                    remove_node(node)
                view.clouds, view.timeline, view.keyframe = {}, {}, 0

    def _notify(self, title: str, body: str, *, color: Any = "blue") -> None:
        if self.server is None:
            return
        for client in self.server.get_clients().values():
            client.add_notification(title, body, auto_close_seconds=6.0, color=color)

    # ---------------------------------------------------------------------------- GUI
    def _build_gui(self) -> None:
        server = self._server()
        gui = server.gui
        ui = self.ui
        gui.configure_theme(control_width="large", dark_mode=False)
        ui.status = gui.add_markdown("**Starting…**")
        ui.progress = gui.add_progress_bar(0.0, animated=True)
        ui.legend = gui.add_html("")  # the 3D view's colours, always in sight
        ui.saved = gui.add_markdown("")  # the last decision and the solve after it, seen from every tab
        tabs = gui.add_tab_group()
        with tabs.add_tab("Review"):
            self._build_review_tab(gui)
        with tabs.add_tab("Edit graph"):
            self.edit.build(gui)
        with tabs.add_tab("Layers"):
            gui.add_markdown("What **this browser** shows (each reviewer chooses their own):")
            ui.layers_box = gui.add_folder("Your layers", expand_by_default=True)  # see _add_view
            ui.top_view = gui.add_button("Top view")
            gui.add_markdown("Edges: teal accepted, magenta rejected, orange kept by the solver, grey dropped; yellow: selected.")
        with tabs.add_tab("Trees"):
            self.trees.build(server)
        with tabs.add_tab("Timeline"):
            gui.add_markdown("The pose, live scan and filter state of one keyframe, in **this browser** (each reviewer scrubs their own):")
            ui.time_box = gui.add_folder("Your timeline", expand_by_default=True)  # see _add_view
        with tabs.add_tab("Plots"):
            gui.add_markdown("Click a point: in the Δ plots it moves **your** timeline there, a loop's bar selects that loop closure, a point of the odometry residuals that edge (Edit graph tab) and your timeline to it.")
            ui.plots_box = gui.add_folder("Your pick", expand_by_default=True)  # see _add_view
            ui.plot_diff = gui.add_plotly(go.Figure(), aspect=0.7, visible=False)
            ui.plot_loops = gui.add_plotly(go.Figure(), aspect=1.4, visible=False)
            ui.plot_odom = gui.add_plotly(go.Figure(), aspect=1.6, visible=False)
            ui.validation = gui.add_markdown("")
        with tabs.add_tab("Export"):
            self._build_export_tab(gui)
        with tabs.add_tab("Log"):
            ui.log_path = gui.add_text("Log file(s)", self._shown_paths(self.paths), hint="comma-separated, relative to the logs folder")
            ui.open = gui.add_button("Open log")
            ui.log_info = gui.add_markdown(f"Logs are opened from the server's logs folder `{self.logs_root.name}/` (`mapreview serve --logs-root DIR`); give paths relative to it.")
        if self.campaign is not None:
            self._build_flights_tab(gui, tabs)
        ui.built = True
        ui.top_view.on_click(lambda ev: self._top_view(ev.client))
        ui.open.on_click(lambda ev: self._open_clicked(str(ui.log_path.value), ev.client))
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(lambda client: None if self._views.pop(client.client_id, None) else None)

    def _build_review_tab(self, gui: viser.GuiApi) -> None:
        ui = self.ui
        ui.trust = gui.add_markdown("")
        ui.trust_check = gui.add_button("Check the reviewed map against the front-end", color="gray", hint="the never-worse rule on the truth-free map figures")
        ui.summary = gui.add_markdown("")
        # each browser's own selection, decision buttons and evidence (see _add_view)
        ui.view_box = gui.add_folder("Your loop closure", expand_by_default=True)
        ui.undoredo = gui.add_button_group("History", ["Undo", "Redo"])
        ui.history = gui.add_markdown("")
        ui.undoredo.on_click(lambda ev: self.undo(client=client_name(ev.client)) if ev.target.value == "Undo" else self.redo(client=client_name(ev.client)))
        ui.trust_check.on_click(lambda ev: threading.Thread(target=self.check_trust, daemon=True).start())

    def _build_export_tab(self, gui: viser.GuiApi) -> None:
        ui = self.ui
        gui.add_markdown("The map of the **current reviewed state**: PLY point cloud, PGM+YAML occupancy grid, trees CSV, TUM trajectories, loop_closures.csv, g2o graph, report.json, plus:")
        for fmt in EXTRA_FORMATS:
            ui.formats[fmt] = gui.add_checkbox(fmt.upper() if fmt != "geojson" else "trees GeoJSON", fmt in ("pcd", "geojson"))
        ui.export_traj = gui.add_dropdown("Trajectory of the map", ["reviewed", "front-end"], initial_value="reviewed", hint="front-end: fall back to the front-end trajectory (e.g. when the reviewed map is worse)")
        ui.export = gui.add_button("Download reviewed map (.zip)", icon=None)
        ui.export_info = gui.add_markdown("")
        ui.export.on_click(lambda ev: threading.Thread(target=self._export_clicked, args=(ev.client,), daemon=True).start())

    # ---------------------------------------------------------------------------- per-browser view
    def _add_view(self, client: viser.ClientHandle) -> _View:
        """A browser's own selection panel, in the shared Review tab: viser nests client
        elements in a server folder, so each browser sees its loop, its buttons and its
        evidence while the decisions and the map stay shared."""
        view = _View(client)
        gui = client.gui
        v = view.g = _ViewGui()
        with self._view_lock, self.ui.view_box:
            v.filter = gui.add_dropdown("Show loops", list(LOOP_FILTERS), initial_value=view.loop_filter, hint="which loops the list and Next ▶ / ◀ Previous go over; undecided: all of them once every loop is decided")
            v.loop = gui.add_dropdown("Loop closure", ["(none)"], hint="sorted most suspicious first: solver status and suspicion score")
            v.nav = gui.add_button_group("Go to", ["◀ Previous", "Next ▶"])
            v.accept = gui.add_button("Accept", color="teal", hint="keep this loop closure in the graph")
            v.reject = gui.add_button("Reject", color="grape", hint="remove this loop closure from the graph")
            v.reset = gui.add_button("Reset", color="gray", hint="leave the decision to the robust solver")
            v.comment = gui.add_text("Comment", "")
            v.evidence = gui.add_markdown("")
            v.evidence_plot = gui.add_plotly(go.Figure(), aspect=0.85, visible=False)  # height / width: two square panels, title and legend
        v.loop.on_update(self._on_loop_dropdown)
        v.filter.on_update(lambda ev: None if self._syncing else self.set_loop_filter(str(ev.target.value), client=ev.client))
        v.nav.on_click(lambda ev: self.step_selection(-1 if "Previous" in ev.target.value else 1, client=ev.client))
        v.accept.on_click(lambda ev: self._decide_clicked(Decision.ACCEPTED, ev))
        v.reject.on_click(lambda ev: self._decide_clicked(Decision.REJECTED, ev))
        v.reset.on_click(lambda ev: self._decide_clicked(Decision.UNDECIDED, ev))
        with self._view_lock, self.ui.layers_box:
            self._add_layer_widgets(view, gui)
            view.layers = layer_groups(client, view.visible)
        with self._view_lock, self.ui.time_box:
            n = len(self.result.frontend) if self.result is not None else 2
            v.time = gui.add_slider("Keyframe", min=0, max=max(n - 1, 1), step=1, initial_value=0)
            v.time_info = gui.add_markdown("")
        v.time.on_update(lambda ev: None if self._syncing else self.show_time(int(ev.target.value), client=ev.client))
        with self._view_lock, self.ui.plots_box:
            # the page script sends a plot click with this browser's token (mapreview.web.page)
            v.plot_mark = gui.add_html(f"<span data-mapreview-view='{view.token}'></span>")
            v.plot_info = gui.add_markdown("")
        self._views[client.client_id] = view
        with self._view_lock:
            self._render_view(view)
            self._show_time(view, view.keyframe)
        return view

    def _add_layer_widgets(self, view: _View, gui: viser.GuiApi) -> None:
        """A browser's measuring tool and layer toggles (in the Layers tab's folder)."""
        assert view.g is not None
        v = view.g
        v.measure = gui.add_checkbox("Measure", False, hint="click two points on the ground plane of the 3D view: their distance")
        v.measure_info = gui.add_markdown("")
        for key, label in LAYERS.items():
            v.show[key] = gui.add_checkbox(label, view.visible[key])
        v.colour_by = gui.add_dropdown("Colour points by", ["trajectory", "time", "height"], initial_value=view.colour_by)
        v.point_size = gui.add_slider("Point size (m)", min=0.01, max=0.3, step=0.01, initial_value=view.point_size)
        for key, box in v.show.items():
            box.on_update(self._layer_toggled(key))
        v.colour_by.on_update(lambda ev: self.style_points(colour_by=str(ev.target.value), client=ev.client))
        v.point_size.on_update(lambda ev: self.style_points(point_size=float(ev.target.value), client=ev.client))
        v.measure.on_update(lambda ev: self.set_measuring(bool(ev.target.value), client=ev.client))

    def _layer_toggled(self, key: str) -> Callable[[viser.GuiEvent[viser.GuiCheckboxHandle]], None]:
        def toggled(ev: viser.GuiEvent[viser.GuiCheckboxHandle]) -> None:
            self.set_layer(key, bool(ev.target.value), client=ev.client)

        return toggled

    def _view(self, client: viser.ClientHandle | None) -> _View:
        """The view of ``client`` (None: the programmatic one)."""
        key = client.client_id if client is not None else None
        view = self._views.get(key)
        if view is None:
            view = _View(client) if client is None or self.server is None else self._add_view(client)
            self._views[key] = view
        self._active = key
        return view

    def _view_of(self, client: viser.ClientHandle | None) -> _View | None:
        """The view of ``client`` if it has one (a browser that went away has none)."""
        return self._views.get(client.client_id if client is not None else None)

    @property
    def selected(self) -> int | None:
        """The loop selected in the view that selected last (each browser has its own)."""
        view = self._views.get(self._active)
        return view.selected if view is not None else None

    @selected.setter
    def selected(self, loop_id: int | None) -> None:
        for view in self._views.values():
            view.selected = loop_id

    # ---------------------------------------------------------------------------- per-browser layers
    def set_layer(self, key: str, visible: bool, *, client: viser.ClientHandle | None) -> None:
        """Show or hide map layer ``key`` (:data:`~mapreview.web.scene.LAYERS`) in ``client``'s
        browser only."""
        view = self._view_of(client)
        if view is None or key not in LAYERS:
            return
        with self._view_lock:
            view.visible[key] = bool(visible)
            if key in view.layers:
                view.layers[key].visible = bool(visible)

    def style_points(self, *, colour_by: str | None = None, point_size: float | None = None, client: viser.ClientHandle | None) -> None:
        """Colour the scans by trajectory, time or height, and their point size, in ``client``'s
        browser only."""
        view = self._view_of(client)
        if view is None:
            return
        with self._view_lock:
            if colour_by is not None:
                view.colour_by = colour_by
            if point_size is not None:
                view.point_size = float(point_size)
            self._draw_client_points(view)

    def _draw_client_points(self, view: _View, names: Sequence[str] | None = None) -> None:
        """A browser's own point clouds when its style is not the shared one (removed when it is)."""
        sc = self.scene
        if view.client is None or sc is None:
            return
        if view.colour_by == sc.colour_by and view.point_size == sc.point_size:
            for h in view.clouds.values():
                remove_node(h)
            view.clouds = {}
            return
        view.clouds.update(sc.client_points(view.client, view.colour_by, view.point_size, names))

    def _draw_all_client_points(self, names: Sequence[str] | None = None) -> None:
        for view in list(self._views.values()):
            if view.clouds or (self.scene is not None and (view.colour_by, view.point_size) != (self.scene.colour_by, self.scene.point_size)):
                try:
                    self._draw_client_points(view, names)
                except RuntimeError:  # a browser that went away meanwhile
                    if self._connected(view):
                        raise

    # ---------------------------------------------------------------------------- measuring
    def set_measuring(self, on: bool, *, client: viser.ClientHandle | None) -> None:
        """Turn ``client``'s measuring tool on or off: while on, each two clicks on the map's
        ground plane (:attr:`MapScene.ground_z`) draw a segment in that browser's scene and show
        its length in its Layers panel; off removes the marks."""
        view = self._view_of(client)
        if view is None or view.client is None or view.g is None:
            return
        scene_api, v = view.client.scene, view.g
        with self._view_lock:
            if bool(on) == view.measuring:
                return
            view.measuring = bool(on)
            self._clear_measure(view)
            if on:
                def clicked(event: viser.SceneClickEvent) -> None:
                    self.measure_click(event.ray_origin, event.ray_direction, client=event.client)

                view.measure_cb = scene_api.on_click()(clicked)
                v.measure_info.content = "Click the first point on the ground."
            else:
                if view.measure_cb is not None:
                    scene_api.remove_click_callback(view.measure_cb)
                view.measure_cb = None
                v.measure_info.content = ""
            if v.measure.value != view.measuring:
                set_value(v.measure, view.measuring)

    def measure_click(self, ray_origin: Sequence[float], ray_direction: Sequence[float], *, client: viser.ClientHandle | None) -> float | None:
        """A click of ``client``'s measuring tool (viser's click ray): the first point of a
        measurement, or the second, which returns the distance between the two (m) on the
        ground plane. A third click starts a new measurement."""
        view = self._view_of(client)
        if view is None or view.client is None or view.g is None or not view.measuring or self.scene is None:
            return None
        z0 = self.scene.ground_z
        hit = ground_hit(ray_origin, ray_direction, z0)
        info = view.g.measure_info
        scene_api = view.client.scene
        with self._view_lock:
            if hit is None:
                info.content = "That click does not meet the ground plane; click on the map."
                return None
            p = np.array([hit[0], hit[1], z0 + 0.2])
            if len(view.measure_pts) != 1:
                self._clear_measure(view)
                # the mark first, then the point: whoever sees the point sees its mark
                view.measure_nodes["a"] = scene_api.add_icosphere("/measure/a", radius=0.3, color=MEASURE_COLOUR, position=(float(p[0]), float(p[1]), float(p[2])), subdivisions=2)
                view.measure_pts = [p]
                info.content = f"First point ({p[0]:.2f}, {p[1]:.2f}) m; click the second."
                return None
            a = view.measure_pts[0]
            view.measure_pts.append(p)
            d = float(np.hypot(*(p[:2] - a[:2])))
            view.measure_nodes["b"] = scene_api.add_icosphere("/measure/b", radius=0.3, color=MEASURE_COLOUR, position=(float(p[0]), float(p[1]), float(p[2])), subdivisions=2)
            view.measure_nodes["line"] = scene_api.add_line_segments(
                "/measure/line", np.array([[a, p]], np.float32), MEASURE_COLOUR, thickness=5.0, thickness_units="screen")
            info.content = (
                f"**Distance: {d:.2f} m** from ({a[0]:.2f}, {a[1]:.2f}) to ({p[0]:.2f}, {p[1]:.2f}) m "
                f"(Δx {p[0] - a[0]:+.2f}, Δy {p[1] - a[1]:+.2f}). Click again for a new measurement.")
            return d

    def _clear_measure(self, view: _View) -> None:
        for h in view.measure_nodes.values():
            remove_node(h)
        view.measure_nodes, view.measure_pts = {}, []

    def take_comment(self, client: viser.ClientHandle | None) -> str:
        """The comment typed in ``client``'s panel, cleared once read."""
        view = self._view_of(client)
        if view is None or view.g is None:
            return ""
        text = str(view.g.comment.value)
        set_value(view.g.comment, "")
        return text

    #: (the Trees tab's name of :meth:`take_comment`)
    _comment = take_comment

    # ---------------------------------------------------------------------------- Edit tab
    def revisits(self, radius_m: float = 3.0, min_gap_s: float = 20.0, limit: int = 30) -> list[tuple[int, int, float]]:
        """Places passed twice that no loop closure ties (:meth:`EditPanel.revisits`)."""
        return self.edit.revisits(radius_m, min_gap_s, limit)

    def align_pair(self, i: int, j: int, guess: np.ndarray | None = None) -> Alignment | None:
        """Align keyframes ``i`` and ``j`` and show the evidence (:meth:`EditPanel.align_pair`)."""
        return self.edit.align_pair(i, j, guess)

    def add_manual_loop(self, *, comment: str = "", client: str = "") -> int | None:
        """Add the last alignment as an accepted loop (:meth:`EditPanel.add_manual_loop`)."""
        return self.edit.add_manual_loop(comment=comment, client=client)

    def worst_odometry(self, limit: int = 15) -> list[int]:
        """Odometry edges, largest whitened residual first (:meth:`EditPanel.worst_odometry`)."""
        return self.edit.worst_odometry(limit)

    def decide_odometry(self, edge: int, decision: Decision | str, *, comment: str = "", client: str = "") -> None:
        """Reject or restore an odometry edge (:meth:`EditPanel.decide_odometry`)."""
        self.edit.decide_odometry(edge, decision, comment=comment, client=client)

    def acknowledge(self, text: str) -> None:
        """Say ``text`` on the acknowledgement line (with where the solve stands)."""
        self._last_saved = text
        self._show_saved()

    def refresh_suspicion(self) -> None:
        """Re-rank the loop closures (after one was added)."""
        s = self.session
        if s is not None:
            with self._view_lock:
                self._suspicion_order = [x.loop_id for x in s.suspicion()]

    def timeline_keyframe(self, client: viser.ClientHandle | None) -> int:
        """The keyframe of ``client``'s timeline (None: the programmatic view's)."""
        view = self._view_of(client)
        return view.keyframe if view is not None else 0

    # ---------------------------------------------------------------------------- Flights tab
    def _campaign_flight(self, paths: Sequence[Path]) -> dict[str, Any] | None:
        """The campaign row of the flight whose logs are ``paths`` (None outside a campaign)."""
        wanted = [Path(p).resolve() for p in paths]
        for row in self.campaign or ():
            if [Path(p).resolve() for p in row.get("logs") or ()] == wanted:
                return row
        return None

    def flight_labels(self) -> list[str]:
        """The Flights picker's entries, in the campaign's triage order (most in need first)."""
        out = []
        for r in self.campaign or ():
            if r["status"] == "failed":
                what = "failed"
            else:
                what = f"{r.get('warnings') or 0} warning(s), loop suspicion {float(r.get('max_suspicion') or 0):.2f}, loops {r.get('loops_kept')}/{r.get('loops')} kept"
            out.append(f"{r['rank']}. {r['flight']} — {what}")
        return out

    def _build_flights_tab(self, gui: viser.GuiApi, tabs: viser.GuiTabGroupHandle) -> None:
        ui, campaign = self.ui, self.campaign or []
        labels = self.flight_labels()
        current = self._campaign_flight(self.paths)
        folder = self.campaign_dir.name if self.campaign_dir is not None else ""
        with tabs.add_tab("Flights"):
            ui.flights_info = gui.add_markdown(
                f"Campaign `{folder}/`: {len(labels)} flight(s), those that need a person first "
                "(failed, then back-end warnings, then the most suspicious loop closures), as in its `index.html`.")
            ui.flight = gui.add_dropdown("Flight", labels, initial_value=labels[campaign.index(current)] if current else labels[0])
            ui.open_flight = gui.add_button("Open flight")
        ui.open_flight.on_click(lambda ev: self.open_flight(labels.index(str(ui.flight.value)), client=ev.client))

    def open_flight(self, index: int, *, client: viser.ClientHandle | None = None) -> None:
        """Review the campaign's flight at ``index`` (triage order); a failed one shows its error."""
        row = (self.campaign or [])[index]
        if row["status"] != "done":
            if client is not None:
                client.add_notification(f"{row['flight']} failed", self._public(f"{row.get('error')} — {row.get('remedy')}"), color="red", auto_close_seconds=10.0)
            return
        self.open([Path(p) for p in row["logs"]])

    # ---------------------------------------------------------------------------- Log tab
    def _shown_paths(self, paths: Sequence[Path]) -> str:
        """Paths as the page shows them: relative to the logs root (a name when outside it)."""
        shown = []
        for p in paths:
            try:
                shown.append(str(Path(p).resolve().relative_to(self.logs_root)))
            except ValueError:
                shown.append(Path(p).name)
        return ", ".join(shown)

    def resolve_log_paths(self, text: str) -> list[Path]:
        """The logs named in the Log tab (comma-separated, relative to the logs root).

        Raises ServerError for an empty entry list, a path that leaves the root (``..``, an
        absolute path elsewhere, a symlink out of it) — without saying whether it exists — and
        for a path below the root that is no log (not .bag/.mcap/.db3, nor a ROS2 bag folder)."""
        entries = [e.strip() for e in text.split(",") if e.strip()]
        if not entries:
            raise ServerError("no log given — type a log's path relative to the logs folder")
        paths = []
        for entry in entries:
            p = (self.logs_root / entry).resolve()
            if not p.is_relative_to(self.logs_root):
                raise ServerError(f"{entry!r} is outside the logs folder {self.logs_root.name}/ — only logs below it can be opened (the server's operator chooses it with --logs-root)")
            rel = p.relative_to(self.logs_root)
            if not (p.is_file() and p.suffix.lower() in LOG_SUFFIXES) and not (p / "metadata.yaml").is_file():
                raise ServerError(f"{str(rel)!r} is not a log in {self.logs_root.name}/ — give a .bag, .mcap or .db3 file or a ROS2 bag folder")
            paths.append(p)
        return paths

    def _open_clicked(self, text: str, client: viser.ClientHandle | None) -> None:
        try:
            paths = self.resolve_log_paths(text)
        except ServerError as exc:  # only the reviewer who asked sees why
            if client is not None:
                client.add_notification("Cannot open this log", str(exc), color="red", auto_close_seconds=10.0)
            return
        self.open(paths)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self._view(client)
        if self.state == "ready" and self.result is not None:
            self._top_view(client)
        elif self.state == "error":
            client.add_notification("Cannot review this log", self.error or "", color="red", auto_close_seconds=10.0)

    # ---------------------------------------------------------------------------- scene
    def _load_scene(self) -> None:
        r, session, _ = self.loaded()
        server = self._server()
        fe = r.frontend
        self.t_s = (np.asarray(fe.stamp_ns) - int(fe.stamp_ns[0])) * 1e-9
        self.scans_body, _ = scan_points_body(r.flight, fe)
        self._scan_z = np.asarray(fe.z_m, float) + laser_in_body(r.flight)[1]  # the scan plane's height per keyframe
        self._truth = truth_at(r.flight, fe.stamp_ns)
        self._T_map_truth = np.zeros(3)
        if self._truth is not None and len(self._truth):
            # Ground truth lives in its own frame (motion capture, simulator world): anchor it
            # at the first keyframe, as the estimates are, so drift shows as divergence.
            self._T_map_truth = compose(fe.poses[0], inverse(self._truth[0]))
            self._truth = compose(self._T_map_truth, self._truth)
        # a scene of this log's keyframes (heights, stamps): a log opened from the Log tab used to
        # be drawn with the first log's, which failed when their keyframe counts differ
        old, sc = self.scene, MapScene(server, fe.stamp_ns, fe.z_m)
        if old is not None:
            old.clear()
            sc.visible, sc.colour_by, sc.point_size = dict(old.visible), old.colour_by, old.point_size
        self.scene = sc
        with server.atomic():
            for name in ("frontend", "window"):
                poses = r.solutions[name].poses
                sc.trajectory(name, poses)
                cloud = project_scans(r.flight, fe, poses, trajectory=name, config=self.config.maps)
                self._clouds[name] = cloud
                sc.scans(name, poses, self.scans_body, self._scan_z)
            if self._truth is not None:
                sc.trajectory("truth", self._truth)
            self._draw_all_client_points(["frontend", "window"])
        n = len(fe)
        for view in list(self._views.values()):  # each browser's timeline: this log's keyframes
            view.keyframe = min(view.keyframe, n - 1)
            if view.g is not None:
                view.g.time.max = max(n - 1, 1)
        self.trees.reset()
        self.ui.validation.content = plots.validation_table(r.flight.report) + "\n\n" + self._report_md(r)
        self._suspicion_order = [s.loop_id for s in session.suspicion()]
        self._trust_md = trust_markdown(r.trust.get("warnings", []), r.trust.get("fallback"), "pipeline")
        self._draw_solution()
        self._update_review_panel()
        for button in self.ui.buttons():
            button.disabled = False
        self.edit.loaded(n)
        for client in server.get_clients().values():
            self._top_view(client)

    def _report_md(self, r: PipelineResult) -> str:
        rows = [f"| {k} | {v:.2f} s |" for k, v in r.timings_s.items()]
        return "**Processing**\n\n| stage | time |\n| --- | --- |\n" + "\n".join(rows)

    def _draw_solution(self, *, panels: bool = True) -> None:
        """Redraw every layer that depends on the reviewed solution (``panels``: and the
        plots and lists, see :meth:`_draw_panels`)."""
        session, r, sc = self.session, self.result, self.scene
        sol = session.solution if session is not None else None
        if session is None or sc is None or r is None or sol is None or self.server is None:
            return
        # the 3D view places the scans itself; the full cloud on the new poses follows in _draw_panels
        # the rows of trees.csv (the stems: groups of landmarks, by the smallest index); the
        # refit radii and spreads of the list come after the acknowledgement (_draw_panels)
        inv = tree_inventory(r.graph, sol)
        n_lm = r.graph.landmark_xy.shape[0]
        self._row_of = np.full(n_lm, -1, dtype=np.int64)
        for row, lms in enumerate(inv.landmark_ids or tuple(np.arange(len(inv))[:, None])):
            self._row_of[np.asarray(lms, dtype=np.int64)] = row
        pairs = np.array([[lp.i, lp.j] for lp in session.loops], int).reshape(-1, 2)
        status = self._loop_statuses()
        api = self._views[None].selected
        sel = session.index(api) if api is not None else None
        with self.server.atomic():
            sc.trajectory("global", sol.poses)
            sc.scans("global", sol.poses, self.scans_body, self._scan_z)
            self._draw_all_client_points(["global"])
            # a row is one stem; a click shows the contour of its first landmark
            ids = inv.landmark_ids or tuple(np.arange(len(inv))[:, None])
            lm_status = np.asarray(sol.landmark_status, dtype=object)
            rejected = (
                np.array([bool(len(m)) and all(lm_status[int(i)] == "rejected" for i in m) for m in ids], bool)
                if lm_status.size == r.graph.landmark_xy.shape[0] else None
            )
            sc.trees(inv.xy_m, inv.radius_m, on_pick=lambda row, client: self.select_tree(int(ids[row][0]), client=client), rejected=rejected)
            sc.loops(sol.poses, pairs, status, sel)
        self._draw_legend(inv, rejected, status)
        for view in list(self._views.values()):  # every browser's timeline pose, on the new solution
            self._show_time(view, view.keyframe)
        if panels:
            self._draw_panels()

    def _draw_panels(self) -> None:
        """What the solution changes outside the 3D view: plots, lists, the selected tree
        (drawn after the acknowledgement, so a decision shows as done first)."""
        session, r = self.session, self.result
        sol = session.solution if session is not None else None
        if session is None or self.scene is None or r is None or sol is None:
            return
        self._clouds["reviewed"] = project_scans(r.flight, r.frontend, sol.poses, trajectory="global", config=self.config.maps)
        self._draw_plots(r, session, sol)
        self.trees.redraw()  # with the cloud, as the exported trees.csv: the same rows, radii and spreads

    def _draw_legend(self, inv: TreeInventory, rejected: np.ndarray | None, status: Sequence[str]) -> None:
        counts: dict[str, int | str] = {f"traj/{k}": "" for k in ("frontend", "window", "global")}
        if self._truth is not None:
            counts["traj/truth"] = ""
        for name, cloud_name in (("frontend", "frontend"), ("window", "window"), ("global", "reviewed")):
            cloud = self._clouds.get(cloud_name, self._clouds.get("frontend"))  # every layer holds the same scans
            if cloud is not None:
                counts[f"points/{name}"] = f"{len(cloud.xyz_m):,}".replace(",", " ")
        n_out = int(np.count_nonzero(rejected)) if rejected is not None else 0
        counts["trees"], counts["trees_out"] = len(inv) - n_out, n_out
        for st in plots.STATUS_COLOURS:
            counts[f"loops/{st}"] = sum(1 for v in status if v == st)
        self.ui.legend.content = legend_html(counts)

    def _draw_plots(self, r: PipelineResult, session: ReviewSession, sol: Solution) -> None:
        trajs = {"frontend": r.solutions["frontend"].poses, "window": r.solutions["window"].poses, "reviewed": sol.poses}
        if self._truth is not None:
            fig = plots.trajectory_differences(self.t_s, trajs, self._truth, "ground truth")
        else:
            fig = plots.trajectory_differences(self.t_s, {k: v for k, v in trajs.items() if k != "reviewed"}, sol.poses, "reviewed trajectory")
        ui = self.ui
        # each figure says what its points are: a click selects it (plot_clicked)
        set_figure(ui.plot_diff, fig.update_layout(meta={"click": "time"}))
        ids = np.array([lp.id for lp in session.loops], int)
        if len(ids):
            n = min(len(ids), len(sol.loop_residual))
            fig = plots.loop_residuals(ids[:n], sol.loop_residual[:n], sol.loop_weight[:n], self._loop_statuses()[:n])
            set_figure(ui.plot_loops, fig.update_layout(meta={"click": "loop"}))
        if len(sol.odom_residual):
            t_edge = self.t_s[np.asarray(r.graph.odom_to, int)]
            set_figure(ui.plot_odom, plots.odometry_residuals(t_edge, sol.odom_residual).update_layout(meta={"click": "odom"}))

    def _top_view(self, client: viser.ClientHandle | None) -> None:
        r, s, server = self.result, self.session, self.server
        sol = s.solution if s is not None else None
        if r is None or sol is None or server is None:
            return
        p = sol.poses
        lo, hi = p[:, :2].min(0), p[:, :2].max(0)
        span = float(max(hi - lo)) if len(p) else 10.0
        centre, z, dist = (lo + hi) / 2, float(np.nanmedian(r.frontend.z_m)), max(1.3 * span, 10.0)
        # Browsers that connect later start from the same view.
        server.initial_camera.position = (float(centre[0]), float(centre[1] - 0.35 * dist), z + dist)
        server.initial_camera.look_at = (float(centre[0]), float(centre[1]), z)
        if client is not None:
            fly_to({0: client}, centre, z, distance_m=dist)

    # ---------------------------------------------------------------------------- plot clicks
    def plot_clicked(self, plot: str, x: str | float, *, client: viser.ClientHandle | None = None) -> str:
        """A click on a point of a plot (its figure's ``layout.meta.click``, its x) in
        ``client``'s browser: ``time`` (the Δ-to-truth plots) moves that browser's timeline to
        the keyframe nearest x (s); ``loop`` (x ``#id``) selects that loop closure; ``odom``
        (x in s) selects the odometry edge ending nearest that time in the Edit graph tab and
        moves the browser's timeline to it. Returns what was picked (also shown in its panel)."""
        r, s, _ = self.loaded()
        if plot == "loop":
            loop_id = int(str(x).lstrip("#").split()[0])
            s.loop(loop_id)  # (a loop of this review)
            self.select_loop(loop_id, client=client)
            picked = f"loop closure #{loop_id}"
        elif plot in ("time", "odom"):
            t = float(x)
            if plot == "odom":
                to = np.asarray(r.graph.odom_to, int)
                e = int(np.argmin(np.abs(self.t_s[to] - t)))
                self.edit.select_edge(e)
                k = int(to[e])
                picked = f"odometry edge {e} (keyframe {k}, t {self.t_s[k]:.1f} s), selected in the Edit graph tab"
            else:
                k = int(np.argmin(np.abs(self.t_s - t)))
                picked = f"keyframe {k} (t {self.t_s[k]:.1f} s)"
            self.show_time(k, client=client)
        else:
            raise MapReviewError(f"unknown plot {plot!r} (one of time, loop, odom)")
        view = self._view_of(client)
        if view is not None and view.g is not None:
            view.g.plot_info.content = f"Picked from the plot: {picked}."
        return picked

    def _plot_click_request(self, token: str, plot: str, x: str) -> None:
        """A plot click from the page script (:mod:`mapreview.web.page`): the browser whose
        view token it carries picks it."""
        view = next((v for v in list(self._views.values()) if v.token == token and v.client is not None), None)
        if view is None:
            log.warning("a plot click from no connected browser (plot %s)", plot)
            return
        try:
            self.plot_clicked(plot, x, client=view.client)
        except (MapReviewError, ValueError, KeyError) as exc:
            log.warning("plot click %s %s not picked: %s", plot, x, exc)

    # ---------------------------------------------------------------------------- review panel
    def _loop_statuses(self) -> list[str]:
        """The solver status of each of the session's loops; a loop added since the last
        solve shows its decision until the re-optimization lands."""
        s = self.session
        if s is None:
            return []
        st = list(s.solution.loop_status) if s.solution is not None else []
        return [str(getattr(st[k], "value", st[k])) if k < len(st) else s.decision(lp.id).value for k, lp in enumerate(s.loops)]

    def _loop_label(self, loop_id: int, status: str | None = None, score: float | None = None) -> str:
        """A loop's entry in the list: id, times, and its solver status and suspicion score
        when given."""
        _, s, _ = self.loaded()
        lp = s.loop(loop_id)
        label = f"#{lp.id}  t {self.t_s[lp.i]:.0f}s ↔ {self.t_s[lp.j]:.0f}s"
        if status is not None:
            label += f" · {status}"
        if score is not None:
            label += f" · score {score:.2f}"
        return label

    def filtered_loops(self, loop_filter: str = "undecided") -> list[int]:
        """The loops a filter (:data:`LOOP_FILTERS`) keeps, most suspicious first; the
        "undecided" filter keeps every loop once all are decided."""
        s = self.session
        if s is None:
            return []
        if loop_filter not in LOOP_FILTERS:
            raise MapReviewError(f"unknown loop filter {loop_filter!r} (one of {', '.join(LOOP_FILTERS)})")
        order = list(self._suspicion_order)
        keep = LOOP_FILTERS[loop_filter]
        kept = [i for i in order if s.decision(i) in keep]
        return kept or (order if loop_filter == "undecided" else [])

    def set_loop_filter(self, loop_filter: str, *, client: viser.ClientHandle | None = None) -> None:
        """Filter ``client``'s loop list and its Next ▶ / ◀ Previous (None: the programmatic
        view). The selection stays (listed even when the filter leaves it out)."""
        if loop_filter not in LOOP_FILTERS:
            raise MapReviewError(f"unknown loop filter {loop_filter!r} (one of {', '.join(LOOP_FILTERS)})")
        with self._view_lock:
            view = self._view(client)
            view.loop_filter = loop_filter
            self._render_view(view)

    def _update_review_panel(self) -> None:
        s = self.session
        if s is None:
            return
        ui = self.ui
        ids = self._suspicion_order
        status = dict(zip([lp.id for lp in s.loops], self._loop_statuses(), strict=True))
        counts = {st: sum(v == st for v in status.values()) for st in plots.STATUS_COLOURS}
        state = "up to date" if s.up_to_date else "re-optimizing…"
        err = f"\n\n**Re-optimization failed:** {s.last_error}" if s.last_error else ""
        ui.trust.content = self._trust_md
        ui.summary.content = (
            f"**{len(ids)} loop closures** — accepted {counts['accepted']}, rejected {counts['rejected']}, "
            f"kept {counts['undecided-kept']}, dropped {counts['undecided-dropped']}. Graph: {state}"
            + (f" (last solve {s.last_solve_s:.2f} s)" if np.isfinite(s.last_solve_s) else "") + err
        )
        for view in list(self._views.values()):
            self._render_view(view)
        ui.history.content = "**History** (newest first)\n\n" + self._history_md(s)

    def _history_md(self, s: ReviewSession) -> str:
        lines = []
        for ev in reversed(s.history(limit=8)):
            lid = s.loop_of_event(ev)
            what = {"decide": "", "undo": "undo → ", "redo": "redo → "}[ev.kind]
            item = self._event_item(ev) if lid is not None or s.landmark_of_event(ev) is not None or s.odometry_of_event(ev) is not None or s.link_of_event(ev) is not None else "loop #?"
            if lid is not None and s.is_manual(lid):
                item += " (added)"
            lines.append(f"- {time.strftime('%H:%M:%S', time.localtime(ev.time_s))} {item}: {what}{ev.decision.value}" + (f" — {ev.comment}" if ev.comment else ""))
        return "\n".join(lines) if lines else "no decisions yet"

    def _render_view(self, view: _View) -> None:
        """One browser's panel: its loop in the list, its buttons, its evidence."""
        try:
            self._render_view_of(view)
        except RuntimeError:  # viser: a handle of a browser that went away meanwhile
            if self._connected(view):
                raise

    def _connected(self, view: _View) -> bool:
        return view.client is None or (self.server is not None and view.client.client_id in self.server.get_clients())

    def _render_view_of(self, view: _View) -> None:
        s, v = self.session, view.g
        if v is None:
            return
        if view.selected is not None and (s is None or view.selected not in self._suspicion_order):
            view.selected = None
        listed = self.filtered_loops(view.loop_filter)
        if view.selected is not None and view.selected not in listed:
            listed = [i for i in self._suspicion_order if i in listed or i == view.selected]
        status = dict(zip([lp.id for lp in s.loops], self._loop_statuses(), strict=True)) if s is not None else {}
        score = {x.loop_id: x.score for x in s.suspicion()} if s is not None else {}
        labels = {i: self._loop_label(i, status.get(i), score.get(i)) for i in listed}
        placeholder = f"(select one of {len(listed)} loop closures)" if listed else f"(no {view.loop_filter} loop closures)"
        self._syncing = True
        try:
            if v.filter.value != view.loop_filter:
                set_value(v.filter, view.loop_filter)
            v.loop.options = [placeholder] + [labels[i] for i in listed]
            set_value(v.loop, labels[view.selected] if view.selected is not None else placeholder)
        finally:
            self._syncing = False
        for button in v.decision_buttons():
            button.disabled = view.selected is None or s is None
        self._update_evidence(view)
        self._highlight(view)

    def _highlight(self, view: _View) -> None:
        """The selected loop's edge in yellow, in this browser only."""
        s, client, r = self.session, view.client, self.result
        sol = s.solution if s is not None else None
        if client is None or r is None or s is None or sol is None:
            return
        if view.selected is None:
            if view.highlight is not None:
                view.highlight.remove()
                view.highlight = None
            return
        lp, z = s.loop(view.selected), r.frontend.z_m
        seg = np.array([[[*sol.poses[lp.i, :2], z[lp.i] + 0.1], [*sol.poses[lp.j, :2], z[lp.j] + 0.1]]], np.float32)
        view.highlight = client.scene.add_line_segments("/map/loops/selected_here", seg, (255, 220, 0), thickness=8.0, thickness_units="screen")

    def _update_evidence(self, view: _View) -> None:
        s, g, r = self.session, view.g, self.result
        if g is None:
            return
        if view.selected is None or s is None or r is None:
            g.evidence.content = ("Select a loop closure (Next ▶ starts with the most suspicious)." if s is not None and s.loops else
                                  "No loop closures were found. Add one the detector missed in the *Edit graph* tab, or look at the odometry edges there." if s is not None else "")
            g.evidence_plot.visible = False
            return
        lp = s.loop(view.selected)
        k = s.index(view.selected)
        sus = {x.loop_id: x for x in s.suspicion()}[lp.id]
        status = self._loop_statuses()[k]
        dis = np.asarray(lp.odom_disagreement, float)
        made = f" · added by the reviewer ({s.manual[lp.id].method})" if s.is_manual(lp.id) else ""
        g.evidence.content = (
            f"**Loop #{lp.id}**: keyframes {lp.i} ↔ {lp.j} (t {self.t_s[lp.i]:.1f} s ↔ {self.t_s[lp.j]:.1f} s){made}\n\n"
            f"Decision: **{s.decision(lp.id).value}** · solver status: **{status}**\n\n"
            f"| evidence | value |\n| --- | --- |\n"
            f"| matched trees (inliers) | {lp.inliers} |\n| alignment RMSE | {lp.rmse_m:.3f} m |\n"
            f"| robust weight | {sus.weight:.2f} |\n| whitened residual | {sus.residual:.2f} |\n"
            f"| odometry disagreement | {np.hypot(dis[0], dis[1]):.2f} m, {np.degrees(abs(dis[2])):.1f}° |\n"
            f"| suspicion score | {sus.score:.2f} |"
        )
        if view.plotted != lp.id:  # the scans of a loop do not change: draw its figure once
            fe = r.frontend
            fig = plots.loop_evidence(lp, self.scans_body[lp.i], self.scans_body[lp.j], relative(fe.poses[lp.i], fe.poses[lp.j]), fe.features[lp.i], fe.features[lp.j])
            set_figure(g.evidence_plot, fig, show=False)
            view.plotted = lp.id
        g.evidence_plot.visible = True

    # ---------------------------------------------------------------------------- actions
    def select_loop(self, loop_id: int | None, *, client: viser.ClientHandle | None = None) -> None:
        """Select a loop closure: highlight it, show its evidence, fly the camera to it
        (``client``'s camera, or every client's when None)."""
        with self._view_lock:
            self._select_loop(loop_id, client)

    def _select_loop(self, loop_id: int | None, client: viser.ClientHandle | None) -> None:
        s, r, server = self.session, self.result, self.server
        sol = s.solution if s is not None else None
        if s is None or self.scene is None or r is None or sol is None or server is None:
            return
        views = [self._view(client)] if client is not None else list(self._views.values())
        for view in views:
            view.selected = loop_id
        if client is None:
            self._active = None
        if loop_id is None:
            for view in views:
                self._render_view(view)
            return
        lp = s.loop(loop_id)
        if client is None:  # the shared highlight is the programmatic selection's
            pairs = np.array([[x.i, x.j] for x in s.loops], int).reshape(-1, 2)
            self.scene.loops(sol.poses, pairs, self._loop_statuses(), s.index(loop_id))
        for view in views:
            self._render_view(view)
        mid = (sol.poses[lp.i, :2] + sol.poses[lp.j, :2]) / 2
        span = float(np.hypot(*(sol.poses[lp.i, :2] - sol.poses[lp.j, :2])))
        clients = {0: client} if client is not None else server.get_clients()
        fly_to(clients, mid, float(r.frontend.z_m[lp.i]), distance_m=max(12.0, 1.5 * span))
        if client is None:
            self._show_time(self._views[None], int(lp.j))

    def step_selection(self, step: int, *, client: viser.ClientHandle | None = None) -> None:
        """Select the next (``step`` > 0) or previous loop closure of the view's filter
        (:meth:`set_loop_filter`; by default the undecided ones, every loop when all are
        decided) in suspicion order from the selected one."""
        with self._view_lock:
            view = self._view(client)
            nxt = self._next_loop(step, view.selected, view.loop_filter)
            if nxt is None:
                return
            if client is not None:
                self._select_loop(nxt, client)
            else:
                self._select_one_api(nxt)

    def _select_one_api(self, loop_id: int) -> None:
        """Select for the programmatic view only (tests, notebooks): the shared highlight."""
        _, s, sol = self.loaded()
        view = self._views[None]
        view.selected = loop_id
        self._active = None
        pairs = np.array([[x.i, x.j] for x in s.loops], int).reshape(-1, 2)
        if self.scene is not None:
            self.scene.loops(sol.poses, pairs, self._loop_statuses(), s.index(loop_id))

    def _next_loop(self, step: int, selected: int | None, loop_filter: str = "undecided") -> int | None:
        s, order = self.session, list(self._suspicion_order)
        if s is None or not order:
            return None
        pool = set(self.filtered_loops(loop_filter))
        if not pool:
            return None
        if selected not in order:
            ring = order if step > 0 else order[::-1]
        else:
            k = order.index(selected)
            ring = order[k + 1:] + order[:k] if step > 0 else order[:k][::-1] + order[k + 1:][::-1]
        return next((i for i in ring if i in pool), selected if selected in pool else None)

    def _on_loop_dropdown(self, ev: viser.GuiEvent[viser.GuiDropdownHandle[str]]) -> None:
        if self._syncing or self.session is None:
            return
        value = str(ev.target.value)
        if value.startswith("#"):
            self.select_loop(int(value[1:].split()[0]), client=ev.client)

    def _decide_clicked(self, decision: Decision, ev: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        self.decide_selected(decision, comment=self.take_comment(ev.client), client=ev.client)

    def decide_selected(self, decision: Decision, *, comment: str = "", client: viser.ClientHandle | None = None) -> int | None:
        """Decide the selected loop closure (the Accept/Reject/Reset buttons), then, after an
        accept or reject, select the next undecided one. Returns the loop decided."""
        view = self._view(client)
        loop_id = view.selected
        if loop_id is None or self.session is None:
            return None
        self.decide(loop_id, decision, comment=comment, client=client_name(client))
        if decision is not Decision.UNDECIDED and view.selected == loop_id:
            self.step_selection(1, client=client)
        return loop_id

    def decide(self, loop_id: int, decision: Decision | str, *, comment: str = "", client: str = "") -> None:
        """Record a decision (committed when this returns); re-optimization follows in the
        background and every browser updates. Repeating the loop's current decision (without
        a comment) records nothing and solves nothing."""
        if self.session is None:
            raise MapReviewError("no review is loaded yet")
        ev = self.session.decide(loop_id, decision, comment=comment, client=client)
        if ev is None:
            self._last_saved = f"Loop #{loop_id} is already **{Decision(decision).value}**: nothing to save."
            self.ui.saved.content = self._last_saved
        else:
            self._last_saved = f"Saved: loop #{loop_id} → **{ev.decision.value}** at {time.strftime('%H:%M:%S', time.localtime(ev.time_s))} (event {ev.seq})"
            self._show_saved()

    def _show_saved(self) -> None:
        """The acknowledgement line: the newest saved event and where the solve stands. Drawn
        from the current state, so the listener and :meth:`decide` may call it in any order."""
        s = self.session
        if s is None or not self.ui.built:
            return
        tail = f"Re-optimized in {s.last_solve_s:.2f} s; the reviewed trajectory moved by up to {self._moved_text}." if s.up_to_date and self._moved_text else "Re-optimizing…" if not s.up_to_date else ""
        self.ui.saved.content = f"{self._last_saved}\n\n{tail}" if tail else self._last_saved

    def undo(self, *, client: str = "") -> None:
        ev = self.session.undo(client=client) if self.session else None
        self._last_saved = f"Undone: {self._event_item(ev)} back to **{ev.decision.value}** (event {ev.seq})" if ev else "Nothing to undo."
        self._show_saved()

    def redo(self, *, client: str = "") -> None:
        ev = self.session.redo(client=client) if self.session else None
        self._last_saved = f"Redone: {self._event_item(ev)} → **{ev.decision.value}** (event {ev.seq})" if ev else "Nothing to redo."
        self._show_saved()

    def _event_item(self, ev: ReviewEvent) -> str:
        s = self.session
        if s is None:
            return "?"
        tree = self.trees.event_item(ev)
        if tree is not None:
            return tree
        lm = s.landmark_of_event(ev)
        od = s.odometry_of_event(ev)
        return f"landmark {lm}" if lm is not None else f"odometry edge {od}" if od is not None else f"loop #{s.loop_of_event(ev)}"

    def decide_landmark(self, landmark: int, decision: Decision | str, *, comment: str = "", client: str = "") -> None:
        """Restore (accepted), reject or reset a tree landmark (see :class:`TreesPanel`)."""
        self.trees.decide_landmark(landmark, decision, comment=comment, client=client)

    def tree_landmarks(self, row: int) -> np.ndarray:
        """The graph's landmarks of tree ``row`` (a row of trees.csv; see :class:`TreesPanel`)."""
        return self.trees.tree_landmarks(row)

    def _tree_label(self, row: int) -> str:
        return self.trees.label(row)

    def select_tree(self, lm: int, *, client: viser.ClientHandle | None = None) -> None:
        """Show one tree's contour in ``client``'s Trees tab (every browser's when None)."""
        self.trees.select_tree(lm, client=client)

    def check_trust(self) -> dict[str, Any]:
        """The never-worse rule on the reviewed map against the front-end map; the verdict
        and its evidence go to the Review tab. Returns the report's ``trust`` part."""
        r, s, _ = self.loaded()
        self.ui.trust.content = "Checking the reviewed map…"
        s.wait_idle(60.0)
        _, _, sol = self.loaded()
        sols = dict(r.solutions)
        sols["global"] = sol
        out = trust_report(r, sol, r.layers(sols))
        self._trust_md = trust_markdown(out["warnings"], None, "reviewed", verdict=out["trust"]["verdicts"][0])
        self.ui.trust.content = self._trust_md
        return out

    def _on_session_change(self, kind: str) -> None:
        """Session listener (any thread): redraw for every browser."""
        with self._view_lock:
            s = self.session
            if self.server is None or s is None or s.solution is None or self.state != "ready":
                return
            t0 = t1 = time.perf_counter()
            if kind == "solution":
                self._suspicion_order = [x.loop_id for x in s.suspicion()]
                prev, sol = s.previous_solution, s.solution
                moved = float(np.max(np.hypot(*(sol.poses[:, :2] - prev.poses[:, :2]).T))) if prev is not None and prev.poses.shape == sol.poses.shape and len(sol.poses) else 0.0
                self._draw_solution(panels=False)
                t1 = time.perf_counter()
                self._moved_text = f"{moved * 1000:.1f} mm" if moved < 0.01 else f"{moved:.3f} m"
            self._show_saved()
            self._update_review_panel()
            if kind == "solution":
                t2 = time.perf_counter()
                self._draw_panels()
                self.edit.update()
                self.last_redraw_s = {"scene": t1 - t0, "review": t2 - t1, "panels": time.perf_counter() - t2}
                log.info("redraw after a solve: %s", ", ".join(f"{k} {v:.2f} s" for k, v in self.last_redraw_s.items()))

    # ---------------------------------------------------------------------------- trees, time
    def show_time(self, k: int, *, client: viser.ClientHandle | None = None) -> None:
        """Move ``client``'s timeline to keyframe ``k``: its pose, live scan and KF state, in
        that browser only (None: the programmatic view's, drawn in the shared scene, which a
        browser shows until it draws its own)."""
        with self._view_lock:
            view = self._view_of(client) or self._view(client)
            self._show_time(view, k)

    def _show_time(self, view: _View, k: int) -> None:
        r, s = self.result, self.session
        sol = s.solution if s is not None else None
        if r is None or sol is None or self.scene is None:
            return
        fe = r.frontend
        k = view.keyframe = int(np.clip(k, 0, len(fe) - 1))
        pose = sol.poses[k]
        try:
            if view.client is None:
                self.scene.current(pose, float(fe.z_m[k]), self.scans_body[k])
            else:
                view.timeline = self.scene.current(pose, float(fe.z_m[k]), self.scans_body[k], scene_api=view.client.scene)
            if view.g is None:
                return
            if int(view.g.time.value) != k:
                self._syncing = True
                try:
                    set_value(view.g.time, k)
                finally:
                    self._syncing = False
            view.g.time_info.content = self._time_md(r, k, pose)
        except RuntimeError:  # viser: a browser that went away meanwhile
            if self._connected(view):
                raise

    def _time_md(self, r: PipelineResult, k: int, pose: np.ndarray) -> str:
        """The Timeline panel of keyframe ``k``: poses, height, the filter's state, the matcher."""
        fe = r.frontend
        j = int(np.clip(np.searchsorted(fe.state_stamp_ns, fe.stamp_ns[k]), 0, max(len(fe.state_stamp_ns) - 1, 0)))
        st = fe.state[j] if len(fe.state) else np.full(6, np.nan)
        return (
            f"**t = {self.t_s[k]:.2f} s**, keyframe {k}/{len(fe) - 1}\n\n"
            f"| | value |\n| --- | --- |\n| reviewed pose | ({pose[0]:.2f}, {pose[1]:.2f}) m, {np.degrees(pose[2]):.1f}° |\n"
            f"| front-end pose | ({fe.poses[k, 0]:.2f}, {fe.poses[k, 1]:.2f}) m |\n| height | {fe.z_m[k]:.2f} m |\n"
            f"| KF position | ({st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f}) m |\n| KF velocity | ({st[3]:.2f}, {st[4]:.2f}, {st[5]:.2f}) m/s |\n"
            f"| matcher | {fe.matcher[k]} ({int(fe.inliers[k])} inliers, residual {float(fe.residual_m[k]):.3f} m) |\n"
            f"| trees seen | {len(fe.features[k])} |"
        )

    # ---------------------------------------------------------------------------- export
    def export(
        self,
        formats: Sequence[str] = ("pcd", "geojson"),
        *,
        trajectory: str = "reviewed",
        progress: Callable[[str], None] | None = None,
    ) -> Path:
        """Write the maps of the current reviewed state to ``out_dir/reviewed`` and return a
        zip of them (``out_dir/reviewed.zip``); ``trajectory`` "front-end" exports the maps on
        the front-end trajectory instead (the fall-back when the reviewed map is worse).
        ``progress`` is told each step (the Export tab shows it). The maps of the reviewed
        trajectory are built once and serve the contract and the extra formats."""
        step = progress or (lambda text: None)
        s, r = self.session, self.result
        if s is None or r is None:
            raise MapReviewError("nothing to export: no review is loaded")
        step("waiting for the solver")
        s.wait_idle(60.0)
        out = self.out_dir / "reviewed"
        _, _, solution = self.loaded()
        if trajectory == "front-end":  # the reviewer falls back to the front-end trajectory
            solution = replace(r.solutions["frontend"], kind="global")
        # the session's graph: with the loops the reviewer added (exported like the others)
        r = replace(r, graph=s.graph) if s.graph is not r.graph else r
        if len(solution.loop_weight) != len(s.graph.loops):  # the front-end fall-back has none
            solution = replace(solution, loop_weight=np.zeros(len(s.graph.loops)), loop_residual=np.zeros(len(s.graph.loops)),
                                loop_status=np.array([LoopStatus.DROPPED] * len(s.graph.loops), dtype=object))
        sols = solutions_with(r, solution)
        step("building the maps")
        layers = r.layers(sols)
        layers["global"].prefetch()  # cloud and grid on threads while the contract is written
        step("writing the output contract")
        files = write_outputs(r, out, solution=solution, decisions=s.decisions)
        if formats:
            step("writing " + ", ".join(formats))
            files += export_maps(out, flight=r.flight, frontend=r.frontend, graph=r.graph, solutions=sols, formats=list(formats), config=self.config.maps, trajectory="global", layers=layers)
        step("zipping")
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for f in sorted(set(files)):
                if Path(f).is_file():
                    zf.write(f, Path(f).relative_to(out))
        zpath = self.out_dir / "reviewed.zip"
        with atomic_path(zpath) as tmp:
            tmp.write_bytes(buf.getvalue())
        self.last_export = zpath
        return zpath

    def _export_progress(self, client: viser.ClientHandle | None) -> tuple[Callable[[str], None], Callable[[], None]]:
        """The export's progress: ``(step, close)``. ``step(text)`` shows the step and the
        seconds so far in the Export tab and in a notification on the browser that asked;
        ``close()`` removes the notification when the export ends (done or failed)."""
        t0 = time.perf_counter()
        note: viser.NotificationHandle | None = None
        try:
            if client is not None:
                note = client.add_notification("Exporting the reviewed map", "starting…", loading=True, with_close_button=False)
        except Exception:  # the browser went away: the Export tab's text still shows it
            note = None

        def step(text: str) -> None:
            self.ui.export_info.content = f"Writing the reviewed map… {text} ({time.perf_counter() - t0:.1f} s)"
            if note is not None:
                note.body = f"{text} ({time.perf_counter() - t0:.1f} s)"

        def close() -> None:
            if note is not None:
                note.remove()

        return step, close

    def _export_clicked(self, client: viser.ClientHandle | None) -> None:
        ui = self.ui
        ui.export.disabled = True
        ui.export_info.content = "Writing the reviewed map…"
        step, close = self._export_progress(client)
        try:
            fmts = [f for f in EXTRA_FORMATS if ui.formats[f].value]
            zpath = self.export(fmts, trajectory=str(ui.export_traj.value), progress=step)
            if client is not None:
                client.send_file_download(f"{self.out_dir.name}_reviewed.zip", zpath.read_bytes(), save_immediately=True)
            ui.export_info.content = f"Written to {path_html(zpath.parent / 'reviewed')} and sent as {zpath.name} ({zpath.stat().st_size / 1e6:.1f} MB)."
        except MapReviewError as exc:
            ui.export_info.content = f"**Export failed:** {exc}"
        except Exception as exc:  # keep serving
            log.exception("export failed")
            ui.export_info.content = f"**Export failed:** {type(exc).__name__}: {exc}"
        finally:
            close()
            ui.export.disabled = False


class _View:
    """One browser's view of the shared review: its selected loop, its panel's widgets, the
    highlight of its selection and which loop its evidence plot shows."""

    def __init__(self, client: viser.ClientHandle | None) -> None:
        self.client = client
        self.selected: int | None = None
        self.loop_filter = "undecided"  # which loops its list and Next ▶ / ◀ Previous go over (LOOP_FILTERS)
        self.g: _ViewGui | None = None  # its widgets (None: the programmatic view has none)
        self.highlight: viser.SceneNodeHandle | None = None
        self.plotted: int | None = None
        self.visible: dict[str, bool] = dict(DEFAULT_VISIBLE)  # its layers (LAYERS) shown or hidden
        self.layers: dict[str, viser.SceneNodeHandle] = {}  # its groups of the layers (scene.layer_groups)
        self.colour_by, self.point_size = "trajectory", DEFAULT_POINT_SIZE
        self.clouds: dict[str, LayerCloud] = {}  # its own point clouds when its style is not the shared one
        self.measuring = False  # its measuring tool (ReviewApp.set_measuring)
        self.measure_pts: list[np.ndarray] = []  # the points clicked so far (0, 1 or 2)
        self.measure_nodes: dict[str, viser.SceneNodeHandle] = {}  # their marks in its scene
        self.measure_cb: Callable[[viser.SceneClickEvent], None] | None = None  # its scene click callback while measuring
        self.keyframe = 0  # its timeline's keyframe (ReviewApp.show_time)
        self.token = secrets.token_hex(8)  # names this browser in its page's plot clicks
        self.timeline: dict[str, viser.SceneNodeHandle] = {}  # its timeline's pose and scan in its scene


def trust_markdown(warnings: Sequence[Mapping[str, Any]], fallback: str | None, what: str, *, verdict: Mapping[str, Any] | None = None) -> str:
    """The Review tab's never-worse panel: each warning with its figures and evidence."""
    if not warnings:
        if verdict is None:
            return f"Map check ({what}): not worse than the front-end map by the truth-free figures."
        figs = ", ".join(f"{k} {v['verdict']}" for k, v in verdict["figures"].items())
        return f"Map check ({what}): **not worse** than the front-end map ({figs})."
    lines = []
    for w in warnings:
        lines.append(f"**⚠ Warning ({what}):** {w['message']}.\n\n*Action:* {w['action']}.")
        rows = [f"| {k} | {_fig(f['frontend'])} | {_fig(f['candidate'])} | {f['verdict']} |" for k, f in w["figures"].items()]
        lines.append("| figure | front-end | this map | |\n| --- | ---: | ---: | --- |\n" + "\n".join(rows))
        ev = w.get("evidence", {})
        if ev.get("landmarks"):
            lm_rows = [f"| landmark {e['id']} | {_fig(e.get('pull_m'))} m | {e['chi2']:.1f} | {e['observations']} |" for e in ev["landmarks"]]
            lines.append("Landmarks pulling most (select one in the Trees tab to reject or restore it):\n\n| landmark | pull | chi-square | observations |\n| --- | ---: | ---: | ---: |\n" + "\n".join(lm_rows))
        if ev.get("loops"):
            lines.append("Loops with the largest residuals: " + ", ".join(f"#{e['id']} ({e['residual']:.1f})" for e in ev["loops"]))
    if fallback:
        lines.append(f"The pipeline fell back ({fallback}); the Export tab can also write the map on the front-end trajectory.")
    else:
        lines.append("The Export tab can write the map on the front-end trajectory instead.")
    return "\n\n".join(lines)


def _fig(v: float | None) -> str:
    return "–" if v is None else f"{float(v):.4g}"




def serve(paths: Sequence[str | Path], config: Config | None = None, out_dir: str | Path | None = None, *, announce: Callable[[str], None] | None = None) -> None:
    """Run the review app until Ctrl-C; every decision is already saved when it stops.

    ``announce(text)`` receives the lines a reviewer needs (the address, with its token);
    the CLI prints them on the terminal."""
    app = ReviewApp(paths, config, out_dir=out_dir).start()
    (announce or log.info)(start_banner(app))
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        log.info("stopping the review app")
    finally:
        app.stop()
