"""The review app's Trees tab: the tree inventory as ``trees.csv`` numbers it, one tree's
contour, and the reviewer's decisions on trees — reject or restore a landmark, merge two trees
that are one stem, split a landmark off a tree.

Decisions are shared (the review session persists them, the solver re-optimizes, every browser
redraws); the view is each browser's own: its selected tree, its sort order, its contour plot
and its buttons are viser client GUI elements nested in the tab's shared folder, as the Review
tab's loop panel is. The programmatic view (``client=None``) has the same state without
widgets, for tests and notebooks.

The inventory shown is the exported one (:func:`mapreview.maps.tree_inventory` on the reviewed
solution and cloud): a merge or split shows as one row more or less, renumbered as
``trees.csv`` will be.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
import plotly.graph_objects as go

from mapreview.errors import MapReviewError
from mapreview.geometry import transform_points
from mapreview.lazy import lazy_module
from mapreview.maps import tree_inventory
from mapreview.maps.trees import fit_circle
from mapreview.review.store import ReviewEvent
from mapreview.types import Decision, Solution, TreeInventory
from mapreview.web import plots

if TYPE_CHECKING:
    import viser

    from mapreview.config import Config
    from mapreview.pipeline import PipelineResult
    from mapreview.review.session import ReviewSession
else:
    viser = lazy_module("viser")

class TreesHost(Protocol):
    """What the Trees panel needs of the app that holds it (:class:`mapreview.web.app.ReviewApp`):
    its result and session, the full-resolution clouds, the lock of its redraws, the truth's
    alignment and the acknowledgement line it shows."""

    _last_saved: str

    @property
    def config(self) -> Config: ...

    @property
    def result(self) -> Any: ...

    @property
    def session(self) -> ReviewSession | None: ...

    @property
    def _clouds(self) -> dict[str, Any]: ...

    @property
    def _view_lock(self) -> AbstractContextManager[Any]: ...

    @property
    def _T_map_truth(self) -> np.ndarray: ...

    def _show_saved(self) -> None: ...


#: the Trees tab's orders: name -> sort key of an inventory row
TREE_SORTS: dict[str, Callable[[TreeInventory, int], float]] = {
    "id": lambda inv, k: float(k),
    "radius (largest first)": lambda inv, k: -float(inv.radius_m[k]),
    "observations (most first)": lambda inv, k: -float(inv.n_obs[k]),
    "contour spread (worst first)": lambda inv, k: -float(np.nan_to_num(float(inv.contour_spread_m[k]), nan=-1.0)),
}
#: how many trees the "Merge with" list offers: the nearest to the selected one
MERGE_CHOICES = 12
NONE = "(none)"


def _set(handle: Any, value: object) -> None:
    """Set a GUI input's value (viser's generic property setter is read-only to mypy)."""
    handle.value = value


class TreeView:
    """One browser's view of the Trees tab (``client`` None: the programmatic one): its
    selected landmark, sort order, the panel's text and, for a browser, its widgets."""

    def __init__(self, client: viser.ClientHandle | None) -> None:
        self.client = client
        self.selected: int | None = None  # a graph landmark (stable across re-solves; rows renumber)
        self.sort = "id"
        self.info = "Click a tree to compare its contour on the initial and the reviewed trajectory."
        self.labels: list[str] = []  # the tree list as shown, in its sort order
        self.sort_box: viser.GuiDropdownHandle[str] | None = None
        self.tree: viser.GuiDropdownHandle[str] | None = None
        self.info_box: viser.GuiMarkdownHandle | None = None
        self.buttons: dict[str, viser.GuiButtonHandle] = {}
        self.merge_with: viser.GuiDropdownHandle[str] | None = None
        self.split_off: viser.GuiDropdownHandle[str] | None = None
        self.comment: viser.GuiTextHandle | None = None
        self.plot: viser.GuiPlotlyHandle | None = None


class TreesPanel:
    """The Trees tab of a :class:`~mapreview.web.app.ReviewApp` (see the module)."""

    def __init__(self, app: TreesHost) -> None:
        self.app = app
        self.inventory: TreeInventory | None = None
        self.row_of = np.zeros(0, dtype=np.int64)  # graph landmark -> inventory row
        self.views: dict[int | None, TreeView] = {None: TreeView(None)}
        self.landmarks: viser.GuiMarkdownHandle | None = None
        self._folder: viser.GuiFolderHandle | None = None
        self._syncing = threading.local()
        self._enabled = False

    @property
    def result(self) -> PipelineResult | None:
        return cast("PipelineResult | None", self.app.result)

    @property
    def session(self) -> ReviewSession | None:
        return self.app.session

    # ---------------------------------------------------------------------------- building
    def build(self, server: viser.ViserServer) -> None:
        """The shared part of the tab (call inside its ``add_tab`` context): the folder that
        holds each browser's panel and the landmark list; browsers get their panel on connect."""
        gui = server.gui
        self._folder = gui.add_folder("Your tree", expand_by_default=True)
        self.landmarks = gui.add_markdown("")
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self._add_client(client)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.views.pop(client.client_id, None)

    def _add_client(self, client: viser.ClientHandle) -> TreeView:
        view = TreeView(client)
        gui = client.gui
        assert self._folder is not None
        with self.app._view_lock, self._folder:
            view.sort_box = gui.add_dropdown("Sort trees by", list(TREE_SORTS), initial_value=view.sort)
            view.tree = gui.add_dropdown("Tree", [NONE], hint="numbered as the rows of trees.csv; or click a tree in the 3D view")
            view.info_box = gui.add_markdown(view.info)
            b = view.buttons
            b["restore"] = gui.add_button("Restore landmark", color="teal", hint="put this landmark in the solve whatever its tests say", disabled=True)
            b["reject"] = gui.add_button("Reject landmark", color="grape", hint="leave this landmark out of the solve", disabled=True)
            b["reset"] = gui.add_button("Reset landmark", color="gray", hint="leave it to the landmark tests", disabled=True)
            view.merge_with = gui.add_dropdown("Merge with tree", [NONE], hint="the trees nearest to this one: the same stem seen as two trees")
            b["merge"] = gui.add_button("Merge trees", color="teal", hint="one stem: their landmarks are tied as one and re-optimized", disabled=True)
            view.split_off = gui.add_dropdown("Landmark of this tree", [NONE], hint="this tree pools several landmarks (a loop's ties or a merge): pick the one that is another stem")
            b["split"] = gui.add_button("Split off landmark", color="grape", hint="keep this landmark apart from the others of the tree", disabled=True)
            view.comment = gui.add_text("Comment on trees", "")
            view.plot = gui.add_plotly(go.Figure(), aspect=1.0, visible=False)
        view.sort_box.on_update(lambda ev: self._on_sort(view))
        view.tree.on_update(lambda ev: self._on_tree_dropdown(view))
        b["restore"].on_click(lambda ev: self._landmark_clicked(view, Decision.ACCEPTED))
        b["reject"].on_click(lambda ev: self._landmark_clicked(view, Decision.REJECTED))
        b["reset"].on_click(lambda ev: self._landmark_clicked(view, Decision.UNDECIDED))
        b["merge"].on_click(lambda ev: self._merge_clicked(view))
        b["split"].on_click(lambda ev: self._split_clicked(view))
        self.views[client.client_id] = view
        with self.app._view_lock:
            self._render(view)
        return view

    def view(self, client: viser.ClientHandle | None) -> TreeView:
        """The view of ``client`` (None: the programmatic one)."""
        key = client.client_id if client is not None else None
        found = self.views.get(key)
        if found is None:
            found = self._add_client(client) if client is not None else TreeView(None)
            self.views[key] = found
        return found

    # ---------------------------------------------------------------------------- state
    def reset(self) -> None:
        """A new log: no inventory yet, nothing selected."""
        self.inventory = None
        self.row_of = np.zeros(0, dtype=np.int64)
        for view in list(self.views.values()):
            view.selected = None
            view.labels = []
            view.info = TreeView(None).info
            if view.plot is not None:
                view.plot.visible = False
            self._render(view)

    def disable(self) -> None:
        """No review loaded: every decision button off."""
        self._enabled = False
        for view in list(self.views.values()):
            for h in view.buttons.values():
                h.disabled = True

    def redraw(self) -> None:
        """After a solve: the exported inventory (with the reviewed cloud), every browser's
        list and selected tree, the landmark list."""
        app, s, r = self.app, self.session, self.result
        if s is None or r is None or s.solution is None:
            return
        inv = tree_inventory(s.graph, s.solution, app._clouds["reviewed"], config=app.config.maps)
        row_of = np.full(len(r.graph.landmark_xy), -1, dtype=np.int64)
        for row, ids in enumerate(inv.landmark_ids or ()):
            row_of[np.asarray(ids, dtype=np.int64)] = row
        self.inventory, self.row_of = inv, row_of
        self._enabled = True
        if self.landmarks is not None:
            self.landmarks.content = landmarks_markdown(s.solution, s.landmark_decisions, self.links_text())
        for view in list(self.views.values()):
            self._render(view)

    def tree_landmarks(self, row: int) -> np.ndarray:
        """The graph's landmarks of tree ``row`` (a row of trees.csv)."""
        inv = self.inventory
        if inv is None:
            raise MapReviewError("no tree inventory yet")
        return np.asarray(inv.landmark_ids[row] if inv.landmark_ids else [row], dtype=np.int64)

    def row(self, landmark: int) -> int:
        """The inventory row (trees.csv id) of a graph landmark, -1 when unknown."""
        return int(self.row_of[landmark]) if 0 <= landmark < len(self.row_of) else -1

    def label(self, row: int) -> str:
        inv = self.inventory
        assert inv is not None
        spread = float(inv.contour_spread_m[row])
        return (f"tree {row} — r {float(inv.radius_m[row]):.2f} m, {int(inv.n_obs[row])} obs"
                + (f", {len(inv.landmark_ids[row])} landmarks" if inv.landmark_ids and len(inv.landmark_ids[row]) > 1 else "")
                + (f", spread {100 * spread:.1f} cm" if np.isfinite(spread) else ""))

    def labels(self, sort: str = "id") -> list[str]:
        """The tree list in ``sort`` order (:data:`TREE_SORTS`)."""
        inv = self.inventory
        if inv is None:
            return []
        key = TREE_SORTS.get(sort, TREE_SORTS["id"])
        return [self.label(k) for k in sorted(range(len(inv)), key=lambda k: key(inv, k))]

    def links_text(self) -> str:
        s = self.session
        rows = s.link_rows() if s is not None else []
        parts = [f"landmark {m[0]} {'merged with' if d is Decision.ACCEPTED else 'split from'} {', '.join(str(i) for i in m[1:])}" for m, d in rows]
        return ("Merges and splits by the reviewer: " + "; ".join(parts)) if parts else ""

    def event_item(self, event: ReviewEvent) -> str | None:
        """A merge's or split's event as the history names it (None: not one)."""
        s = self.session
        m = s.link_of_event(event) if s is not None else None
        if m is None:
            return None
        return f"trees: landmark {m[0]} with {', '.join(str(i) for i in m[1:])}"

    # ---------------------------------------------------------------------------- selecting
    def select_tree(self, landmark: int, *, client: viser.ClientHandle | None = None) -> None:
        """Show one tree's contour (the tree of graph landmark ``landmark``) in ``client``'s
        panel, or in every panel when None."""
        with self.app._view_lock:
            r = self.result
            if r is None or self.session is None or not 0 <= int(landmark) < r.graph.landmark_xy.shape[0]:
                return
            views = [self.view(client)] if client is not None else list(self.views.values())
            for view in views:
                view.selected = int(landmark)
                self._render(view)

    def _on_sort(self, view: TreeView) -> None:
        if getattr(self._syncing, "on", False) or view.sort_box is None:
            return
        view.sort = str(view.sort_box.value)
        with self.app._view_lock:
            self._render(view)

    def _on_tree_dropdown(self, view: TreeView) -> None:
        if getattr(self._syncing, "on", False) or view.tree is None or self.inventory is None:
            return
        value = str(view.tree.value)
        if value.startswith("tree "):
            self.select_tree(int(self.tree_landmarks(int(value.split()[1]))[0]), client=view.client)

    # ---------------------------------------------------------------------------- deciding
    def _comment(self, view: TreeView) -> str:
        if view.comment is None:
            return ""
        text = str(view.comment.value).strip()
        _set(view.comment, "")
        return text

    def _who(self, view: TreeView) -> str:
        return str(view.client.client_id) if view.client is not None else ""

    def _landmark_clicked(self, view: TreeView, decision: Decision) -> None:
        if view.selected is None:
            return
        self.decide_landmark(view.selected, decision, comment=self._comment(view), client=self._who(view))

    def _saved(self, text: str) -> None:
        self.app._last_saved = text
        self.app._show_saved()

    @staticmethod
    def _stamp(ev: ReviewEvent) -> str:
        return f"at {time.strftime('%H:%M:%S', time.localtime(ev.time_s))} (event {ev.seq})"

    def decide_landmark(self, landmark: int, decision: Decision | str, *, comment: str = "", client: str = "") -> None:
        """Restore (accepted), reject or reset a tree landmark (committed when this returns);
        re-optimization follows in the background."""
        s = self.session
        if s is None:
            raise MapReviewError("no review is loaded yet")
        ev = s.decide_landmark(landmark, decision, comment=comment, client=client)
        if ev is None:
            self._saved(f"Landmark {landmark} is already **{Decision(decision).value}**: nothing to save.")
        else:
            self._saved(f"Saved: landmark {landmark} → **{ev.decision.value}** {self._stamp(ev)}")

    def merge_trees(self, row_a: int, row_b: int, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Merge inventory rows ``row_a`` and ``row_b`` (trees.csv ids) into one tree: their
        landmarks are tied as one in the graph (re-optimized in the background) and the
        inventory lists them once. Committed when this returns."""
        s = self.session
        if s is None or self.inventory is None:
            raise MapReviewError("no review is loaded yet")
        if row_a == row_b or not (0 <= row_a < len(self.inventory) and 0 <= row_b < len(self.inventory)):
            raise MapReviewError(f"merging needs two different trees of 0..{len(self.inventory) - 1}, got {row_a} and {row_b}")
        a, b = self.tree_landmarks(row_a), self.tree_landmarks(row_b)
        ev = s.merge_landmarks(a.tolist(), b.tolist(), comment=comment, client=client)
        if ev is None:
            self._saved(f"Trees {row_a} and {row_b} are merged already: nothing to save.")
        else:
            self._saved(f"Saved: trees {row_a} and {row_b} merged (landmarks {', '.join(map(str, a))} + {', '.join(map(str, b))}) {self._stamp(ev)}")
        return ev

    def split_landmark(self, landmark: int, *, comment: str = "", client: str = "") -> ReviewEvent | None:
        """Split graph landmark ``landmark`` off the tree the inventory pools it into: it
        stays a tree of its own (re-optimized in the background). Committed when this returns."""
        s = self.session
        if s is None or self.inventory is None:
            raise MapReviewError("no review is loaded yet")
        row = self.row(int(landmark))
        tree = self.tree_landmarks(row) if row >= 0 else np.zeros(0, dtype=np.int64)
        if len(tree) < 2:
            raise MapReviewError(f"landmark {landmark} is a tree of its own: nothing to split")
        ev = s.split_landmark(int(landmark), tree.tolist(), comment=comment, client=client)
        if ev is None:
            self._saved(f"Landmark {landmark} is split off already: nothing to save.")
        else:
            self._saved(f"Saved: landmark {landmark} split off tree {row} {self._stamp(ev)}")
        return ev

    def _merge_clicked(self, view: TreeView) -> None:
        if view.selected is None or view.merge_with is None or not str(view.merge_with.value).startswith("tree "):
            return
        other = int(str(view.merge_with.value).split()[1])
        self.merge_trees(self.row(view.selected), other, comment=self._comment(view), client=self._who(view))

    def _split_clicked(self, view: TreeView) -> None:
        if view.split_off is None or not str(view.split_off.value).startswith("landmark "):
            return
        lm = int(str(view.split_off.value).split()[1])
        tree = self.tree_landmarks(self.row(lm))
        self.split_landmark(lm, comment=self._comment(view), client=self._who(view))
        view.selected = int(next(i for i in tree if int(i) != lm))  # stay on the tree it left

    # ---------------------------------------------------------------------------- drawing
    def _render(self, view: TreeView) -> None:
        """One panel: its list, its tree's text, contour and choices (under the view lock)."""
        try:
            self._render_of(view)
        except RuntimeError:  # viser: a handle of a browser that went away meanwhile
            if view.client is not None and view.client.client_id in self.views:
                raise

    def _render_of(self, view: TreeView) -> None:
        inv = self.inventory
        view.labels = self.labels(view.sort)
        row = self.row(view.selected) if view.selected is not None else -1
        fit = self._fit(view.selected) if view.selected is not None and inv is not None else None
        if view.selected is not None and fit is not None:
            view.info = self._tree_info(view.selected, fit)
        self._syncing.on = True
        try:
            if view.tree is not None:
                view.tree.options = view.labels or [NONE]
                if row >= 0:
                    _set(view.tree, self.label(row))
            if view.sort_box is not None and view.sort_box.value != view.sort:
                _set(view.sort_box, view.sort)
            if view.merge_with is not None:
                view.merge_with.options = self._merge_choices(row) or [NONE]
            if view.split_off is not None:
                members = self.tree_landmarks(row) if row >= 0 else np.zeros(0, dtype=np.int64)
                view.split_off.options = [f"landmark {int(i)}" for i in members] if len(members) > 1 else [NONE]
        finally:
            self._syncing.on = False
        if view.info_box is not None:
            view.info_box.content = view.info
        on = self._enabled and view.selected is not None
        for key, h in view.buttons.items():
            h.disabled = not on or (key == "split" and (view.split_off is None or view.split_off.options[0] == NONE)) or (key == "merge" and row < 0)
        if view.plot is not None and view.selected is not None and fit is not None:
            fig = self._contour(view.selected, fit)
            if fig is not None:
                fig.update_layout(meta={"aspect": float(view.plot.aspect)})
                view.plot.figure = fig
                view.plot.visible = True

    def _merge_choices(self, row: int) -> list[str]:
        """The trees nearest to ``row``, nearest first."""
        inv = self.inventory
        if inv is None or row < 0:
            return []
        d = np.hypot(*(inv.xy_m - inv.xy_m[row]).T)
        d[row] = np.inf
        near = [int(k) for k in np.argsort(d, kind="stable")[:MERGE_CHOICES] if np.isfinite(d[k])]
        return [f"{self.label(k)} · {d[k]:.2f} m away" for k in near]

    def _contour_clouds(self, lm: int, centre: np.ndarray, window: float) -> dict[str, np.ndarray]:
        r = self.result
        assert r is not None
        out = {}
        kfs = np.unique(np.asarray(r.graph.obs_pose)[np.asarray(r.graph.obs_landmark) == lm])
        for name in ("frontend", "reviewed"):
            cloud = self.app._clouds[name]
            xy = cloud.xyz_m[:, :2].astype(float)
            near = np.isin(cloud.keyframe, kfs) & (np.hypot(*(xy - centre).T) < window)
            out[name] = xy[near]
        return out

    def _fit(self, lm: int) -> tuple[np.ndarray, float, dict[str, np.ndarray], str]:
        """The landmark's centre and radius (refit to its reviewed contour when it pins them),
        its contour points per trajectory and the refit's words."""
        r, s = self.result, self.session
        assert r is not None and s is not None and s.solution is not None
        centre = np.asarray(s.solution.landmark_xy[lm], float)
        radius = float(r.graph.landmark_radius_m[lm])
        window = radius + 1.0
        clouds = self._contour_clouds(lm, centre, window)
        fitted, words = clouds["reviewed"], ""
        if len(fitted) >= 5:
            p, _, rms = fit_circle(fitted, centre, radius)
            if np.hypot(*(p[:2] - centre)) < window and 0 < p[2] < 2 * window:
                centre, radius = p[:2], float(p[2])
                words = f"; refit r = {radius:.2f} m, RMS {rms:.3f} m"
        return centre, radius, clouds, words

    def _tree_info(self, lm: int, fit: tuple[np.ndarray, float, dict[str, np.ndarray], str]) -> str:
        r, s = self.result, self.session
        if r is None or s is None or s.solution is None:
            return ""
        sol = s.solution
        _, _, clouds, words = fit
        radius = float(r.graph.landmark_radius_m[lm])
        row = self.row(lm)
        lms = ", ".join(str(int(x)) for x in self.tree_landmarks(row)) if row >= 0 else str(lm)
        head = f"**Tree {row}** (row of trees.csv; graph landmark {lms})" if row >= 0 else f"**Landmark {lm}**"
        info = f"{head}: graph radius {radius:.2f} m, {len(clouds['reviewed'])} contour points{words}"
        inv = self.inventory
        if inv is not None and row >= 0:
            info += f"\n\nIn trees.csv: centre ({inv.xy_m[row, 0]:.2f}, {inv.xy_m[row, 1]:.2f}) m, r {float(inv.radius_m[row]):.2f} m"
        status = np.asarray(sol.landmark_status, dtype=object)
        if status.size > lm:
            reason = str(sol.landmark_reason[lm]) or "passes its tests"
            cost = float(sol.landmark_cost[lm]) if len(sol.landmark_cost) > lm else float("nan")
            info += f"\n\nLandmark status: **{status[lm]}** ({reason})"
            if np.isfinite(cost):
                n_obs = int(np.count_nonzero(np.asarray(r.graph.obs_landmark) == lm))
                info += f"; chi-square {cost:.1f} over {n_obs} observations"
            info += f"; reviewer: {s.landmark_decision(lm).value}"
        return info

    def _contour(self, lm: int, fit: tuple[np.ndarray, float, dict[str, np.ndarray], str]) -> go.Figure | None:
        r = self.result
        if r is None or self.session is None:
            return None
        centre, radius, clouds, _ = fit
        truth = None
        tt = r.flight.truth_trees
        if tt is not None and len(tt):
            xy_true = transform_points(self.app._T_map_truth, tt.xy_m)
            near = np.hypot(*(xy_true - centre).T) < radius + 2.0
            truth = (xy_true[near], tt.radius_m[near])
        return plots.tree_contour(lm, centre, radius, clouds, truth)


def landmarks_markdown(solution: Solution, decisions: dict[int, Decision], links: str = "") -> str:
    """The Trees tab's list: how many landmarks are in the solve, and each one left out with
    its reason (violet discs in the 3D view); ``links``: the reviewer's merges and splits."""
    status = np.asarray(solution.landmark_status, dtype=object)
    if status.size == 0:
        return links
    reason = np.asarray(solution.landmark_reason, dtype=object)
    out = np.flatnonzero(status != "kept")
    counts: dict[str, int] = {}
    for i in out:
        counts[str(reason[i])] = counts.get(str(reason[i]), 0) + 1
    head = f"**Landmarks**: {int((status == 'kept').sum())} in the solve, {len(out)} left out" + (
        " (" + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())) + ")" if counts else ""
    ) + f"; observation noise × {solution.landmark_noise_scale:.2f}. Left-out trees are violet."
    rows = [f"- landmark {int(i)}: {reason[i]}" for i in out[:40]]
    if len(out) > 40:
        rows.append(f"- … and {len(out) - 40} more")
    restored = [int(k) for k, d in decisions.items() if Decision(d) is Decision.ACCEPTED]
    if restored:
        rows.append("Restored by the reviewer: " + ", ".join(f"landmark {k}" for k in sorted(restored)))
    if links:
        rows.append(links)
    return head + ("\n\n" + "\n".join(rows) if rows else "")
