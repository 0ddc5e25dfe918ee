"""The Trees tab on the sample forest log, without a browser: WebSocket clients send what a
browser sends (a dropdown's new value, a button press). Each browser selects its own tree;
reviewer A merges two trees that are one stem (the log is reviewed with loop detection off, so
each pass over a tree makes a landmark of its own), splits it again, undoes and redoes; the
inventory the tab lists is the exported trees.csv; a restart restores the merge."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from viser import _messages
from webtools import Browsers, until

from mapreview.config import Config
from mapreview.geometry import transform_points


def _config() -> Config:
    return Config().with_overrides("web", port=0).with_overrides("backend", loop_min_separation_s=1e6)


def _start(log, out):
    from mapreview.web.app import ReviewApp

    app = ReviewApp([log], _config(), out_dir=out).start()
    assert app.wait_ready(900), app.error
    return app


def _press(browsers: Browsers, k: int, handle) -> None:
    browsers.send(k, _messages.GuiUpdateMessage(handle._impl.uuid, {"value": True}))


def _choose(browsers: Browsers, k: int, handle, prefix: str) -> str:
    option = next(o for o in handle.options if o.startswith(prefix))
    browsers.send(k, _messages.GuiUpdateMessage(handle._impl.uuid, {"value": option}))
    return option


def _duplicate(app) -> tuple[int, int, np.ndarray]:
    """Two rows of the inventory that are one true stem: of the true trees listed twice or
    more, the one whose two most observed rows are furthest apart. Returns the rows and the
    true centre."""
    inv = app.trees.inventory
    tt = app.result.flight.truth_trees
    true_xy = transform_points(app._T_map_truth, tt.xy_m)
    d = np.hypot(*(inv.xy_m[:, None, :] - true_xy[None]).transpose(2, 0, 1))
    owner, err = d.argmin(1), d.min(1)
    best = None
    for t in np.unique(owner[err < 0.3]):
        rows = sorted(np.flatnonzero((owner == t) & (err < 0.3)).tolist(), key=lambda k: -int(inv.n_obs[k]))
        if len(rows) >= 2:
            gap = float(np.hypot(*(inv.xy_m[rows[0]] - inv.xy_m[rows[1]])))
            if best is None or gap > best[0]:
                best = (gap, rows[0], rows[1], true_xy[t])
    assert best is not None, "the two passes make duplicate landmarks"
    return best[1], best[2], best[3]


def test_merge_and_split_trees_per_browser_export_and_restart(sample_logs, tmp_path):
    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing (make it with `mapreview simulate --out {log}`)")
    out = tmp_path / "out"
    app = _start(log, out)
    try:
        s = app.session
        assert len(s.loops) == 0
        until(lambda: app.trees.inventory is not None)
        n0 = len(app.trees.inventory)
        row_a, row_b, true = _duplicate(app)
        inv0 = app.trees.inventory
        lms_a, lms_b = app.tree_landmarks(row_a).tolist(), app.tree_landmarks(row_b).tolist()
        err_a, err_b = (float(np.hypot(*(inv0.xy_m[k] - true))) for k in (row_a, row_b))
        with Browsers(app, 2) as browsers:
            a, b = browsers.client(0), browsers.client(1)
            until(lambda: a.client_id in app.trees.views and b.client_id in app.trees.views)
            va, vb = app.trees.views[a.client_id], app.trees.views[b.client_id]
            until(lambda: va.tree.options[0].startswith("tree 0 "), what="A's tree list")
            # each browser its own tree: A picks row_a from its list, B another one
            _choose(browsers, 0, va.tree, f"tree {row_a} ")
            until(lambda: va.selected in lms_a, what="A's selection")
            other = next(k for k in range(1, n0) if k not in (row_a, row_b))  # not the list's first: no change to send
            _choose(browsers, 1, vb.tree, f"tree {other} ")
            until(lambda: vb.selected is not None and app.trees.row(vb.selected) == other, what="B's selection")
            until(lambda: vb.info_box.content.startswith(f"**Tree {other}**"), what="B's panel")
            assert va.selected in lms_a and va.info_box.content.startswith(f"**Tree {row_a}**")

            # A merges its tree with the duplicate, chosen among the nearest trees
            until(lambda: any(o.startswith(f"tree {row_b} ") for o in va.merge_with.options), what="the merge choices")
            _choose(browsers, 0, va.merge_with, f"tree {row_b} ")
            until(lambda: str(va.merge_with.value).startswith(f"tree {row_b} "))
            _press(browsers, 0, va.buttons["merge"])
            until(lambda: len(s.landmark_links) == 1, what="the merge")
            assert s.wait_idle(300)
            until(lambda: len(app.trees.inventory) == n0 - 1, 300.0, what="the inventory after the merge")
            inv1 = app.trees.inventory
            k = app.trees.row(lms_a[0])
            assert sorted(app.tree_landmarks(k).tolist()) == sorted(lms_a + lms_b)
            err_m = float(np.hypot(*(inv1.xy_m[k] - true)))
            gap0 = float(np.hypot(*(inv0.xy_m[row_a] - inv0.xy_m[row_b])))
            sol = s.solution
            gap1 = float(np.hypot(*(sol.landmark_xy[lms_a[0]] - sol.landmark_xy[lms_b[0]])))
            print(f"forest_loop, loop detection off: trees {row_a} + {row_b} (landmarks {lms_a} + {lms_b}) merged; "
                  f"rows {n0} -> {len(inv1)}; the two passes {gap0 * 100:.2f} cm apart -> {gap1 * 100:.2f} cm; "
                  f"centre to the true stem {err_a * 100:.2f} / {err_b * 100:.2f} cm as two trees, {err_m * 100:.2f} cm merged; "
                  f"solve {s.last_solve_s:.2f} s")
            assert gap1 < 0.02
            assert err_m <= max(err_a, err_b) + 0.01
            # shared decision, own views: B's panel stays on B's tree; the history says who
            assert vb.selected in app.tree_landmarks(app.trees.row(vb.selected)) and va.selected in lms_a
            until(lambda: f"trees: landmark {lms_a[0]}" in app.ui.history.content or f"trees: landmark {lms_b[0]}" in app.ui.history.content)
            assert s.history()[-1].client == str(a.client_id)

            # the tab lists what is exported
            zpath = app.export([])
            with open(zpath.parent / "reviewed" / "trees.csv") as f:
                rows = list(csv.DictReader(f))
            assert len(rows) == len(app.trees.inventory) == n0 - 1
            assert [[int(v) for v in r["landmarks"].split()] for r in rows] == [app.tree_landmarks(i).tolist() for i in range(len(rows))]
            assert len(va.labels) == len(rows)

            # A splits one landmark off the merged tree again
            app.trees.select_tree(lms_b[0], client=a)
            until(lambda: any(o == f"landmark {lms_b[0]}" for o in va.split_off.options), what="the split choices")
            _choose(browsers, 0, va.split_off, f"landmark {lms_b[0]}")
            until(lambda: va.split_off.value == f"landmark {lms_b[0]}")
            _press(browsers, 0, va.buttons["split"])
            until(lambda: len(s.link_rows()) == 2, what="the split")
            assert s.wait_idle(300)
            until(lambda: len(app.trees.inventory) == n0, 300.0, what="the inventory after the split")
            assert app.trees.row(lms_a[0]) != app.trees.row(lms_b[0])
            # undo the split, undo the merge, redo the merge
            app.undo(client="A")
            assert s.wait_idle(300)
            until(lambda: len(app.trees.inventory) == n0 - 1, 300.0)
            app.undo(client="A")
            assert s.wait_idle(300)
            until(lambda: len(app.trees.inventory) == n0, 300.0)
            app.redo(client="A")
            assert s.wait_idle(300)
            until(lambda: len(app.trees.inventory) == n0 - 1, 300.0)
    finally:
        app.stop()

    app = _start(log, out)  # restart: the merge is restored
    try:
        until(lambda: app.trees.inventory is not None and len(app.trees.inventory) == n0 - 1, 300.0, what="the restored merge")
        assert app.trees.row(lms_a[0]) == app.trees.row(lms_b[0])
    finally:
        app.stop()
