"""The review app's graph edits on the sample forest log, without a browser: a loop closure the
detector missed added by hand (aligned, persisted, restored after a restart, re-optimized), a
bad odometry edge rejected, each browser with its own selection, tree numbers as in trees.csv.

The log is reviewed with loop detection and tree landmarks off, so the global solution is the
front-end's drift and a loop added at a revisit has something to close."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from webtools import Browsers, until

from mapreview.config import Config
from mapreview.types import Decision


def _config() -> Config:
    return (Config().with_overrides("web", port=0)
            .with_overrides("backend", loop_min_separation_s=1e6, use_landmarks=False))


@pytest.fixture(scope="module")
def flight(sample_logs, tmp_path_factory):
    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing (make it with `mapreview simulate --out {log}`)")
    return log, tmp_path_factory.mktemp("edits") / "out"


def _start(flight):
    from mapreview.web.app import ReviewApp

    log, out = flight
    app = ReviewApp([log], _config(), out_dir=out).start()
    assert app.wait_ready(900), app.error
    return app


def _ate(app) -> float:
    """RMS distance of the reviewed trajectory to the (first-keyframe anchored) truth."""
    p = app.session.solution.poses
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - app._truth[:, :2]) ** 2, axis=1))))


def test_add_a_missed_loop_reject_an_odometry_edge_and_restart(flight):
    app = _start(flight)
    try:
        s = app.session
        assert len(s.loops) == 0
        before = _ate(app)
        revisits = app.revisits()
        assert revisits, "the figure-eight passes the take-off point twice"
        # the first revisit whose trees match
        added = None
        for i, j, _ in revisits[:10]:
            a = app.align_pair(i, j)
            if a is not None and a.ok:
                added = app.add_manual_loop(comment="missed by the detector", client="A")
                break
        assert added is not None, [app.align_pair(i, j).summary() for i, j, _ in revisits[:3]]
        assert s.wait_idle(300)
        after = _ate(app)
        k = s.index(added)
        print(f"added loop #{added} ({a.summary()}): ATE to truth {before:.3f} -> {after:.3f} m, residual {s.solution.loop_residual[k]:.2f}")
        assert s.solution.loop_status[k] == "accepted" and after < before
        assert "added and **accepted**" in app.edit.add_info.content
        until(lambda: "(added)" in app.ui.history.content)

        # the added loop is exported like the detected ones
        zpath = app.export([])
        with open(zpath.parent / "reviewed" / "loop_closures.csv") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 1 and rows[0]["status"] == "accepted" and int(rows[0]["inliers"]) == a.match.inliers, rows
        assert float(rows[0]["dx"]) == pytest.approx(float(a.match.rel_pose[0]), abs=1e-3)

        # the odometry edges listed worst first; reject the worst
        worst = app.worst_odometry()
        res = s.solution.odom_residual
        assert worst[0] == int(np.argmax(res)) and all(res[a] >= res[b] for a, b in zip(worst, worst[1:], strict=False))
        until(lambda: app.edit.odom_edge.options[0].startswith(f"edge {worst[0]}:"))  # the listener redraws after the solve
        poses = s.solution.poses.copy()
        app.decide_odometry(worst[0], Decision.REJECTED, client="A")
        assert s.wait_idle(300)
        assert s.odometry_decision(worst[0]) is Decision.REJECTED
        assert float(np.max(np.abs(s.solution.poses - poses))) > 1e-6  # the solve changed
        until(lambda: "(rejected)" in " ".join(app.edit.odom_edge.options))
        ate_edited = _ate(app)
    finally:
        app.stop()

    # a restart restores the added loop, the rejected edge and the re-optimized state
    app = _start(flight)
    try:
        s = app.session
        assert s.wait_idle(300)
        assert list(s.manual) == [added] and s.decision(added) is Decision.ACCEPTED
        assert s.odometry_decision(worst[0]) is Decision.REJECTED
        assert _ate(app) == pytest.approx(ate_edited, rel=1e-3, abs=1e-4)
        # undo (the edge), undo (the loop): back to the detector's graph
        s.undo(client="B")
        s.undo(client="B")
        assert s.wait_idle(300)
        assert _ate(app) == pytest.approx(before, rel=1e-3, abs=1e-4)
        s.redo(client="B")
        assert s.wait_idle(300) and s.decision(added) is Decision.ACCEPTED
    finally:
        app.stop()


def test_each_browser_has_its_own_selection_and_tree_numbers_match_trees_csv(sample_logs, tmp_path):
    from mapreview.web.app import ReviewApp

    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing")
    app = ReviewApp([log], Config().with_overrides("web", port=0), out_dir=tmp_path / "out").start()
    try:
        assert app.wait_ready(900), app.error
        s = app.session
        assert len(s.loops) >= 3
        with Browsers(app, 2):
            a, b = list(app.server.get_clients().values())[:2]
            until(lambda: a.client_id in app._views and b.client_id in app._views)
            app.step_selection(1, client=a)
            sel_a = app._views[a.client_id].selected
            assert sel_a is not None
            app.step_selection(1, client=b)
            app.step_selection(1, client=b)
            sel_b = app._views[b.client_id].selected
            assert sel_b not in (None, sel_a)
            assert app._views[a.client_id].selected == sel_a  # B's Next ▶ left A alone
            assert app._views[a.client_id].g.loop.value.startswith(f"#{sel_a} ")
            assert app._views[b.client_id].g.loop.value.startswith(f"#{sel_b} ")
            # B decides its loop: shared decision, A's selection stays
            app.decide_selected(Decision.REJECTED, client=b)
            assert s.decision(sel_b) is Decision.REJECTED
            assert app._views[a.client_id].selected == sel_a
            assert s.wait_idle(300)
            until(lambda: "Decision: **rejected**" in app._views[b.client_id].g.evidence.content or app._views[b.client_id].selected != sel_b)
            assert app._views[a.client_id].selected == sel_a
            s.decide(sel_b, Decision.UNDECIDED)
            assert s.wait_idle(300)

        # tree numbers: the app's rows are trees.csv's rows
        zpath = app.export([])
        with open(zpath.parent / "reviewed" / "trees.csv") as f:
            rows = list(csv.DictReader(f))
        inv = app.trees.inventory
        assert len(rows) == len(inv)
        api = app.trees.view(None)  # the programmatic view's list and panel text
        labels = api.labels
        for row in rows[:: max(len(rows) // 25, 1)]:
            k = int(row["id"])
            ids = [int(v) for v in row["landmarks"].split()]
            assert [int(v) for v in app.tree_landmarks(k)] == ids
            assert any(lab.startswith(f"tree {k} ") for lab in labels)
            app.select_tree(ids[0])
            assert api.info.startswith(f"**Tree {k}**")
            assert float(row["radius"]) == pytest.approx(float(inv.radius_m[k]), abs=1e-3)
    finally:
        app.stop()
