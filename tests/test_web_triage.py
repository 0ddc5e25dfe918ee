"""Triage and measuring in the review app on the sample log, without a browser: WebSocket
clients send what a browser sends (the loop filter's new value, clicks in the 3D view) and the
server's panels and scene answer.

- the filter of the loop list (undecided / all / accepted / rejected): the list shows the loops
  it keeps with status and score, Next ▶ / ◀ Previous visit those only, per browser;
- the measuring tool: two clicks on the ground plane give the distance between the points."""

from __future__ import annotations

import numpy as np
import pytest
from viser import _messages
from webtools import Browsers, until

from mapreview.types import Decision


def _clear(app) -> None:
    s = app.session
    for lp in s.loops:
        s.decide(lp.id, Decision.UNDECIDED)
    assert s.wait_idle(300)


def _listed(view) -> list[int]:
    """The loop ids in a view's dropdown (after the placeholder)."""
    return [int(o[1:].split()[0]) for o in view.g.loop.options if o.startswith("#")]


def _visits(app, client, step: int, n: int) -> list[int]:
    seen = []
    for _ in range(n):
        app.step_selection(step, client=client)
        seen.append(app._views[client.client_id].selected)
    return seen


def test_loop_filter_sets_the_list_and_next(app):
    s = app.session
    _clear(app)
    order = list(app._suspicion_order)
    accepted, rejected = set(order[0:2]), set(order[2:5])
    for lid in accepted:
        s.decide(lid, Decision.ACCEPTED)
    for lid in rejected:
        s.decide(lid, Decision.REJECTED)
    assert s.wait_idle(300)
    undecided = set(order) - accepted - rejected
    with Browsers(app, 2) as browsers:
        a, b = browsers.client(0), browsers.client(1)
        until(lambda: a.client_id in app._views and b.client_id in app._views)
        va, vb = app._views[a.client_id], app._views[b.client_id]
        until(lambda: set(_listed(va)) == undecided, what="the default filter (undecided)")
        assert va.loop_filter == "undecided" and va.g.filter.value == "undecided"
        # each entry shows the solver status and the suspicion score
        score = {x.loop_id: x.score for x in s.suspicion()}
        status = dict(zip([lp.id for lp in s.loops], app._loop_statuses(), strict=True))
        for o in va.g.loop.options[1:]:
            i = int(o[1:].split()[0])
            assert status[i].startswith("undecided") and o.endswith(f" · {status[i]} · score {score[i]:.2f}")
        assert set(_visits(app, a, 1, 2 * len(order))) == undecided

        # A picks "rejected" in its dropdown, as its browser would send it
        browsers.send(0, _messages.GuiUpdateMessage(va.g.filter._impl.uuid, {"value": "rejected"}))
        until(lambda: va.loop_filter == "rejected", what="the filter update")
        app.select_loop(None, client=a)
        assert _listed(va) == [i for i in app._suspicion_order if i in rejected]  # most suspicious first
        labels = [o for o in va.g.loop.options if o.startswith("#")]
        assert all("· rejected · score " in o for o in labels)
        for o in labels:
            i = int(o[1:].split()[0])
            assert o.endswith(f"score {score[i]:.2f}")
        seen = _visits(app, a, 1, 2 * len(rejected))
        assert set(seen) == rejected and seen[: len(rejected)] == [i for i in app._suspicion_order if i in rejected]
        back = _visits(app, a, -1, len(rejected))
        assert set(back) == rejected and back[0] != seen[-1]
        # B's list and Next are still the undecided ones
        assert vb.loop_filter == "undecided" and set(_listed(vb)) == undecided
        assert set(_visits(app, b, 1, len(order))) <= undecided

        app.set_loop_filter("accepted", client=a)
        assert set(_listed(va)) == accepted | {va.selected}  # and the selection, kept
        assert set(_visits(app, a, 1, 4)) == accepted
        app.set_loop_filter("all", client=a)
        assert _listed(va) == list(app._suspicion_order)
        assert set(_visits(app, a, 1, len(order))) == set(order)

        # rejecting under the "rejected" filter moves on to the next rejected loop
        app.set_loop_filter("rejected", client=a)
        lid = sorted(undecided)[0]
        app.select_loop(lid, client=a)
        assert lid in _listed(va)  # the selection stays listed though the filter leaves it out
        app.decide_selected(Decision.REJECTED, client=a)
        assert va.selected in rejected and s.decision(lid) is Decision.REJECTED
        assert s.wait_idle(300)
        until(lambda: set(_listed(va)) == rejected | {lid})

        # with nothing left to show Next does nothing; "undecided" shows every loop once all are decided
        app.set_loop_filter("accepted", client=b)
        for lid in accepted:
            s.decide(lid, Decision.UNDECIDED)
        assert s.wait_idle(300)
        until(lambda: _listed(vb) == [] or _listed(vb) == [vb.selected])
        app.select_loop(None, client=b)
        assert _listed(vb) == [] and _visits(app, b, 1, 1) == [None]
        assert "(no accepted loop closures)" in vb.g.loop.options
    for lp in s.loops:
        s.decide(lp.id, Decision.REJECTED)
    assert s.wait_idle(300)
    assert app.filtered_loops("undecided") == list(app._suspicion_order)
    _clear(app)


def _click(browsers: Browsers, k: int, origin, target) -> None:
    """Client ``k`` clicks where the ray from ``origin`` through ``target`` goes, as viser's
    page reports a click in the 3D view."""
    d = np.asarray(target, float) - np.asarray(origin, float)
    d /= np.linalg.norm(d)
    browsers.send(k, _messages.ScenePointerMessage(
        event_type="click", ray_origin=tuple(map(float, origin)), ray_direction=tuple(map(float, d)), screen_pos=((0.5, 0.5),), modifier=None))


def test_measure_two_clicks_on_the_ground(app):
    z0 = app.scene.ground_z
    with Browsers(app, 2) as browsers:
        a, b = browsers.client(0), browsers.client(1)
        until(lambda: a.client_id in app._views and b.client_id in app._views)
        va, vb = app._views[a.client_id], app._views[b.client_id]
        browsers.send(0, _messages.GuiUpdateMessage(va.g.measure._impl.uuid, {"value": True}))  # A ticks "Measure"
        until(lambda: va.measuring, what="the Measure toggle")
        assert not vb.measuring and "first point" in va.g.measure_info.content
        # A clicks straight down on (10, -4), then obliquely from a camera 30 m up onto (13, 0)
        _click(browsers, 0, (10.0, -4.0, z0 + 40.0), (10.0, -4.0, z0))
        until(lambda: len(va.measure_pts) == 1, what="the first point")
        np.testing.assert_allclose(va.measure_pts[0][:2], (10.0, -4.0), atol=1e-6)
        assert "a" in va.measure_nodes and "line" not in va.measure_nodes
        _click(browsers, 0, (-5.0, 20.0, z0 + 30.0), (13.0, 0.0, z0))
        until(lambda: "Distance" in va.g.measure_info.content, what="the distance")
        assert "**Distance: 5.00 m**" in va.g.measure_info.content  # |(3, 4)|
        line = va.measure_nodes["line"]
        np.testing.assert_allclose(np.asarray(line.points)[0, :, :2], [(10.0, -4.0), (13.0, 0.0)], atol=1e-4)
        # B's clicks measure nothing (its tool is off), and B has no marks
        _click(browsers, 1, (0.0, 0.0, z0 + 30.0), (1.0, 1.0, z0))
        # a ray that misses the plane is refused; a third click starts a new measurement
        _click(browsers, 0, (0.0, 0.0, z0 + 30.0), (1.0, 0.0, z0 + 31.0))
        until(lambda: "does not meet" in va.g.measure_info.content, what="the refused click")
        assert vb.measure_pts == [] and vb.measure_nodes == {} and vb.g.measure_info.content == ""
        assert len(va.measure_pts) == 2
        _click(browsers, 0, (2.0, 2.0, z0 + 30.0), (2.0, 2.0, z0))
        until(lambda: len(va.measure_pts) == 1, what="a new measurement")
        assert "line" not in va.measure_nodes
        assert app.measure_click((2.0, 2.0, z0 + 10.0), (0.6, 0.8, -1.0), client=a) == pytest.approx(10.0)  # (6, 8) m further
        # off: the marks go and clicks do nothing
        app.set_measuring(False, client=a)
        assert va.measure_nodes == {} and va.measure_pts == [] and not va.g.measure.value
        assert app.measure_click((0.0, 0.0, z0 + 10.0), (0.0, 0.0, -1.0), client=a) is None and va.measure_pts == []


def test_plot_click_picks_for_the_browser_that_clicked(app):
    """A click on a plot's point, as the page script sends it (the point's x and the clicking
    browser's view token to /__mapreview/plot-click): a loop's bar selects that loop, a point
    of the Δ plots moves the timeline, one of the odometry residuals selects that edge — in the
    browser that clicked only."""
    import urllib.parse
    import urllib.request

    from mapreview.web.page import CLICK_PATH

    s = app.session
    with Browsers(app, 2) as browsers:
        a, b = browsers.client(0), browsers.client(1)
        until(lambda: a.client_id in app._views and b.client_id in app._views)
        va, vb = app._views[a.client_id], app._views[b.client_id]
        # every figure names what its points are (the page script reads it)
        assert [h.figure.layout.meta["click"] for h in (app.ui.plot_diff, app.ui.plot_loops, app.ui.plot_odom)] == ["time", "loop", "odom"]
        loop_id = app._suspicion_order[-1]

        def click(view, plot: str, x: str) -> None:
            q = urllib.parse.urlencode({"view": view.token, "plot": plot, "x": x})
            with urllib.request.urlopen(f"http://127.0.0.1:{app.port}{CLICK_PATH}?{q}", timeout=60) as r:
                assert r.status == 204

        click(va, "loop", f"#{loop_id}")
        until(lambda: va.selected == loop_id and va.g.loop.value.startswith(f"#{loop_id} "), what="A's loop picked from the plot")
        assert vb.selected != loop_id
        until(lambda: f"loop closure #{loop_id}" in va.g.plot_info.content, what="A's pick shown")
        t = float(app.t_s[len(app.t_s) // 3])
        click(va, "time", f"{t + 0.01:.3f}")
        k = len(app.t_s) // 3
        until(lambda: va.keyframe == k, what="A's timeline moved from the Δ plot")
        assert vb.keyframe == 0
        edge = int(np.argmax(np.nan_to_num(s.solution.odom_residual)))
        to = int(app.result.graph.odom_to[edge])
        click(vb, "odom", f"{app.t_s[to]:.4f}")
        until(lambda: app.edit.odom_selected == edge and vb.keyframe == to, what="B's odometry edge picked")
        assert app.edit.odom_edge.value.startswith(f"edge {edge}:") and va.keyframe == k
        # a click with no browser's token picks nothing
        q = urllib.parse.urlencode({"view": "nobody", "plot": "loop", "x": f"#{app._suspicion_order[0]}"})
        urllib.request.urlopen(f"http://127.0.0.1:{app.port}{CLICK_PATH}?{q}", timeout=60).close()
        assert va.selected == loop_id
