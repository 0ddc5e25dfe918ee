"""The review app's Edit graph tab: add a loop closure the detector missed, reject a bad
odometry edge.

:class:`EditPanel` holds the tab's widgets (shared by every browser) and its actions; the
app (:class:`mapreview.web.app.ReviewApp`) builds it, redraws it after each solve
(:meth:`EditPanel.update`) and forwards its public verbs (``align_pair``, ``add_manual_loop``,
``revisits``, ``worst_odometry``, ``decide_odometry``). The maths is the review's:
:func:`mapreview.review.manual.align_keyframes` aligns, the session records and re-optimizes.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Protocol

import numpy as np
import plotly.graph_objects as go

from mapreview.errors import MapReviewError
from mapreview.geometry import relative
from mapreview.lazy import lazy_module
from mapreview.review.manual import Alignment, align_keyframes
from mapreview.types import Decision, LoopCandidate
from mapreview.web import plots
from mapreview.web.widgets import client_name, set_figure, set_value

if TYPE_CHECKING:
    import viser
    from scipy import spatial

    from mapreview.config import Config
    from mapreview.pipeline import PipelineResult
    from mapreview.review.session import ReviewSession
    from mapreview.types import Solution
else:
    spatial = lazy_module("scipy.spatial")


class EditHost(Protocol):
    """What the Edit graph tab needs of the app that holds it (:class:`mapreview.web.app.ReviewApp`):
    the loaded review, the keyframe times and body-frame scans, each browser's timeline keyframe
    and comment, and the acknowledgement line."""

    @property
    def config(self) -> Config: ...

    @property
    def session(self) -> ReviewSession | None: ...

    @property
    def t_s(self) -> np.ndarray: ...

    @property
    def scans_body(self) -> np.ndarray: ...

    @property
    def last_saved(self) -> str: ...

    def loaded(self) -> tuple[PipelineResult, ReviewSession, Solution]: ...

    def timeline_keyframe(self, client: viser.ClientHandle | None) -> int: ...

    def take_comment(self, client: viser.ClientHandle | None) -> str: ...

    def acknowledge(self, text: str) -> None: ...

    def refresh_suspicion(self) -> None: ...


class EditPanel:
    """The Edit graph tab of one app: its widgets (made by :meth:`build`) and its actions."""

    revisit: viser.GuiDropdownHandle[str]
    add_from: viser.GuiNumberHandle[int]
    add_to: viser.GuiNumberHandle[int]
    add_pick: viser.GuiButtonGroupHandle
    add_align: viser.GuiButtonHandle
    add_loop: viser.GuiButtonHandle
    add_info: viser.GuiMarkdownHandle
    add_plot: viser.GuiPlotlyHandle
    odom_edge: viser.GuiDropdownHandle[str]
    odom_reject: viser.GuiButtonHandle
    odom_reset: viser.GuiButtonHandle
    odom_info: viser.GuiMarkdownHandle

    def __init__(self, app: EditHost) -> None:
        self.app = app
        self.pending: Alignment | None = None  # the last successful alignment shown
        self.odom_selected: int | None = None  # the odometry edge decided last
        self.built = False
        self._syncing = False  # options being set: their on_update is no reviewer's choice

    # ---------------------------------------------------------------------------- widgets
    def build(self, gui: viser.GuiApi) -> None:
        """The tab's widgets, in the tab being built."""
        gui.add_markdown("**Add a missed loop closure**: pick two keyframes of one place passed twice (move the Timeline to each and press *From* / *To*, or type them, or pick a revisit), *Align*, look at the evidence, *Add loop*.")
        self.revisit = gui.add_dropdown("Revisits without a loop", ["(none)"], hint="places passed twice (within 3 m, 20 s apart) that no loop closure ties")
        self.add_from = gui.add_number("From keyframe", 0, min=0, step=1)
        self.add_to = gui.add_number("To keyframe", 0, min=0, step=1)
        self.add_pick = gui.add_button_group("Timeline pose as", ["From", "To"])
        self.add_align = gui.add_button("Align", color="blue", hint="match the trees of the two keyframes (ICP when they do not match), from the current solution as guess", disabled=True)
        self.add_loop = gui.add_button("Add loop", color="teal", hint="add the aligned pair as an accepted loop closure (undoable)", disabled=True)
        self.add_info = gui.add_markdown("")
        self.add_plot = gui.add_plotly(go.Figure(), aspect=0.85, visible=False)  # height / width: two square panels, title and legend
        gui.add_markdown("**Odometry edges**, largest residual first: reject a bad one and the solve replaces it by a constant-velocity prediction with a wide covariance.")
        self.odom_edge = gui.add_dropdown("Odometry edge", ["(none)"])
        self.odom_reject = gui.add_button("Reject edge", color="grape", disabled=True)
        self.odom_reset = gui.add_button("Restore edge", color="gray", disabled=True)
        self.odom_info = gui.add_markdown("")
        self.built = True
        self.revisit.on_update(lambda ev: self._on_revisit(str(ev.target.value)))
        self.add_pick.on_click(lambda ev: self._pick_timeline(ev.target.value, ev.client))
        self.add_align.on_click(lambda ev: None if self.align_pair(int(self.add_from.value), int(self.add_to.value)) else None)
        self.add_loop.on_click(self._add_loop_clicked)
        self.odom_reject.on_click(lambda ev: self._odom_clicked(Decision.REJECTED, ev))
        self.odom_reset.on_click(lambda ev: self._odom_clicked(Decision.UNDECIDED, ev))

    def buttons(self) -> tuple[viser.GuiButtonHandle, ...]:
        """The buttons that act on a loaded review (disabled while none is)."""
        return (self.add_align, self.add_loop, self.odom_reject, self.odom_reset) if self.built else ()

    def loaded(self, n_keyframes: int) -> None:
        """A review was loaded: keyframe ranges, Align enabled, lists drawn."""
        self.add_from.max = self.add_to.max = max(n_keyframes - 1, 0)
        self.add_align.disabled = False
        self.update()

    def update(self) -> None:
        """Redraw the lists after a solve: the odometry edges and the revisits."""
        if not self.built:
            return
        self._update_odometry()
        t_s = self.app.t_s
        self._syncing = True
        try:
            self.revisit.options = ["(pick a revisit)"] + [f"kf {i} ↔ kf {j}: {d:.1f} m apart, t {t_s[i]:.0f} s ↔ {t_s[j]:.0f} s" for i, j, d in self.revisits()]
        finally:
            self._syncing = False

    def _pick_timeline(self, which: str, client: viser.ClientHandle | None) -> None:
        """From / To: the keyframe of the pressing browser's timeline."""
        k = self.app.timeline_keyframe(client)
        set_value(self.add_from if which == "From" else self.add_to, k)

    def _on_revisit(self, value: str) -> None:
        if self._syncing or not value.startswith("kf "):
            return
        a, b = (int(x) for x in re.findall(r"kf (\d+)", value)[:2])
        set_value(self.add_from, a)
        set_value(self.add_to, b)
        self.align_pair(a, b)

    # ---------------------------------------------------------------------------- manual loops
    def revisits(self, radius_m: float = 3.0, min_gap_s: float = 20.0, limit: int = 30) -> list[tuple[int, int, float]]:
        """Places passed twice on the reviewed trajectory that no loop closure ties:
        ``(i, j, distance)``, one per pass (the closest pair), nearest first."""
        s = self.app.session
        sol = s.solution if s is not None else None
        if s is None or sol is None:
            return []
        p = sol.poses[:, :2]
        t = self.app.t_s
        tied = np.array([[lp.i, lp.j] for lp in s.loops if s.decision(lp.id) is not Decision.REJECTED], int).reshape(-1, 2)
        out: list[tuple[int, int, float]] = []
        for i, j in sorted(spatial.cKDTree(p).query_pairs(radius_m)):
            if t[j] - t[i] < min_gap_s:
                continue
            if len(tied) and np.any((np.abs(t[tied[:, 0]] - t[i]) < min_gap_s / 2) & (np.abs(t[tied[:, 1]] - t[j]) < min_gap_s / 2)):
                continue
            d = float(np.hypot(*(p[i] - p[j])))
            same = next((k for k, (a, b, _) in enumerate(out) if abs(t[a] - t[i]) < min_gap_s / 2 and abs(t[b] - t[j]) < min_gap_s / 2), None)
            if same is None:
                out.append((int(i), int(j), d))
            elif d < out[same][2]:
                out[same] = (int(i), int(j), d)
        return sorted(out, key=lambda x: x[2])[:limit]

    def align_pair(self, i: int, j: int, guess: np.ndarray | None = None) -> Alignment | None:
        """Align keyframes ``i`` and ``j`` (trees, then ICP) from ``guess`` (pose of j in i;
        default: the current solution's) and show the evidence; returns the Alignment (None
        when ``i`` and ``j`` are one keyframe)."""
        app = self.app
        r, s, sol = app.loaded()
        n = len(r.frontend)
        i, j = sorted((int(np.clip(i, 0, n - 1)), int(np.clip(j, 0, n - 1))))
        if i == j:
            self.add_info.content = "From and To are the same keyframe: pick two passes over one place."
            self.add_loop.disabled = True
            return None
        self._syncing = True
        try:
            set_value(self.add_from, i)
            set_value(self.add_to, j)
        finally:
            self._syncing = False
        guess = relative(sol.poses[i], sol.poses[j]) if guess is None else np.asarray(guess, float)
        fe, scans, t_s = r.frontend, app.scans_body, app.t_s
        a = align_keyframes(i, j, guess, fe.features[i], fe.features[j], scans[i], scans[j], app.config.backend, app.config.frontend)
        self.pending = a if a.ok else None
        shown = LoopCandidate(-1, i, j, int(fe.stamp_ns[i]), int(fe.stamp_ns[j]), a.match.rel_pose, a.match.cov,
                              a.match.matches if a.method == "features" else np.zeros((0, 2), int), a.match.inliers, a.match.rmse_m, np.zeros(3))
        self.add_info.content = (
            f"**Keyframes {i} ↔ {j}** (t {t_s[i]:.1f} s ↔ {t_s[j]:.1f} s, {float(np.hypot(*guess[:2])):.2f} m apart now): "
            + a.summary() + (". *Add loop* makes it an accepted loop closure." if a.ok else ". Try another pair, or move the timeline to a pose nearer the first pass.")
        )
        fig = plots.loop_evidence(shown, scans[i], scans[j], guess, fe.features[i], fe.features[j], before="before: current solution", after=f"after: {a.method or 'no'} alignment")
        set_figure(self.add_plot, fig)
        self.add_loop.disabled = not a.ok
        return a

    def add_manual_loop(self, *, comment: str = "", client: str = "") -> int | None:
        """Add the last successful alignment as an accepted loop closure (committed when
        this returns; re-optimization follows). Returns its loop id."""
        a, s, app = self.pending, self.app.session, self.app
        if a is None or s is None:
            return None
        loop_id, ev = s.add_loop(a.i, a.j, a.match.rel_pose, a.match.cov, inliers=a.match.inliers, rmse_m=a.match.rmse_m, method=a.method, comment=comment, client=client)
        app.refresh_suspicion()
        app.acknowledge(f"Saved: loop #{loop_id} (keyframes {a.i} ↔ {a.j}, {a.method}) added and **accepted** (event {ev.seq})" if ev is not None
                        else f"Loop #{loop_id} was added and is accepted already: nothing to save.")
        self.add_loop.disabled = True
        self.add_info.content += f"\n\n{app.last_saved}"
        return loop_id

    def _add_loop_clicked(self, ev: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        try:
            self.add_manual_loop(comment=self.app.take_comment(ev.client), client=client_name(ev.client))
        except MapReviewError as exc:
            self.add_info.content = f"**Cannot add this loop:** {exc}"

    # ---------------------------------------------------------------------------- odometry edges
    def worst_odometry(self, limit: int = 15) -> list[int]:
        """Odometry edges by whitened residual in the current solution, largest first."""
        s = self.app.session
        sol = s.solution if s is not None else None
        if sol is None or not len(sol.odom_residual):
            return []
        res = np.nan_to_num(np.asarray(sol.odom_residual, float), nan=0.0)
        return [int(e) for e in np.argsort(-res, kind="stable")[:limit]]

    def odom_label(self, e: int) -> str:
        """An odometry edge's entry in the list."""
        r, s, sol = self.app.loaded()
        k = int(r.graph.odom_to[e])
        rejected = " (rejected)" if s.odometry_decision(e) is Decision.REJECTED else ""
        return f"edge {e}: kf {int(r.graph.odom_from[e])}→{k}, t {self.app.t_s[k]:.1f} s, residual {float(sol.odom_residual[e]):.1f}, {r.frontend.matcher[k]}{rejected}"

    def select_edge(self, edge: int) -> None:
        """Select odometry edge ``edge`` in the list (listed if it was not: a click on the
        odometry plot picks any edge), ready for Reject / Restore."""
        self.odom_selected = int(edge)
        self._update_odometry()

    def _update_odometry(self) -> None:
        r, s, sol = self.app.loaded()
        rejected = [e for e, d in s.odometry_decisions.items() if d is Decision.REJECTED]
        picked = [self.odom_selected] if self.odom_selected is not None and self.odom_selected < len(sol.odom_residual) else []
        shown = list(dict.fromkeys(self.worst_odometry() + sorted(rejected) + picked))
        self._syncing = True
        try:
            self.odom_edge.options = [self.odom_label(e) for e in shown] or ["(none)"]
            if self.odom_selected in shown:
                set_value(self.odom_edge, self.odom_label(self.odom_selected))
        finally:
            self._syncing = False
        fe, to = r.frontend, np.asarray(r.graph.odom_to, int)
        rows = [f"| {e} | {float(sol.odom_residual[e]):.1f} | {fe.matcher[to[e]]} | {int(fe.inliers[to[e]])} | {s.odometry_decision(e).value} |" for e in shown[:8]]
        self.odom_info.content = "| edge | residual | matcher | inliers | decision |\n| ---: | ---: | --- | ---: | --- |\n" + "\n".join(rows) if rows else "No odometry edges."
        for button in (self.odom_reject, self.odom_reset):
            button.disabled = False  # (set while loading too: the state turns "ready" after the first draw)

    def _odom_clicked(self, decision: Decision, ev: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
        value = str(self.odom_edge.value)
        if value.startswith("edge "):
            self.decide_odometry(int(value.split()[1].rstrip(":")), decision, client=client_name(ev.client))

    def decide_odometry(self, edge: int, decision: Decision | str, *, comment: str = "", client: str = "") -> None:
        """Reject (or restore) odometry edge ``edge``; committed when this returns."""
        s = self.app.session
        if s is None:
            raise MapReviewError("no review is loaded yet")
        self.odom_selected = int(edge)
        ev = s.decide_odometry(edge, decision, comment=comment, client=client)
        self.app.acknowledge(f"Odometry edge {edge} is already **{Decision(decision).value}**: nothing to save." if ev is None
                             else f"Saved: odometry edge {edge} → **{ev.decision.value}** (event {ev.seq})")
        self.odom_info.content = self.app.last_saved
