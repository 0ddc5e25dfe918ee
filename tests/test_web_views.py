"""Each browser's own view of one shared review, without a browser: two WebSocket clients on
the sample log, one hides layers and colours its scans by time, the other keeps the defaults;
a decision from either is shared. The layer groups and own point clouds are the nodes viser
sends to one client only (mapreview.web.scene.layer_groups, MapScene.client_points)."""

from __future__ import annotations

import numpy as np
from webtools import Browsers, until

from mapreview.types import Decision
from mapreview.web.scene import DEFAULT_VISIBLE, LAYERS


def test_layers_and_point_style_are_per_browser_decisions_shared(app):  # noqa: F811
    s = app.session
    with Browsers(app, 2):
        a, b = list(app.server.get_clients().values())
        until(lambda: a.client_id in app._views and b.client_id in app._views)
        va, vb = app._views[a.client_id], app._views[b.client_id]
        assert set(va.layers) == set(LAYERS) and {k: h.visible for k, h in va.layers.items()} == DEFAULT_VISIBLE
        app.set_layer("points/global", False, client=a)
        app.set_layer("trees", False, client=a)
        app.set_layer("points/frontend", True, client=b)
        app.style_points(colour_by="time", point_size=0.12, client=a)
        assert not va.layers["points/global"].visible and not va.layers["trees"].visible
        assert vb.layers["points/global"].visible and vb.layers["trees"].visible and vb.layers["points/frontend"].visible
        assert not va.layers["points/frontend"].visible
        # the shared nodes stay shown: the groups decide per browser
        assert app.scene._handles["points/global"].visible
        assert set(va.clouds) == {"frontend", "window", "global"} and vb.clouds == {}
        assert va.clouds["global"].point_size == 0.12 and app.scene._handles["points/global"].point_size != 0.12
        assert not np.array_equal(va.clouds["global"].colors, app.scene._handles["points/global"].colors)

        # A selects one loop, B another; A's decision is shared, A's layers stay A's
        order = app._suspicion_order
        app.select_loop(order[0], client=a)
        app.select_loop(order[1], client=b)
        before = va.clouds["global"]
        app.decide_selected(Decision.REJECTED, client=a)
        assert s.wait_idle(300)
        until(lambda: va.clouds["global"] is not before)  # A's own cloud follows the re-optimization
        np.testing.assert_allclose(va.clouds["global"].points, app.scene._handles["points/global"].points)
        assert s.decision(order[0]) is Decision.REJECTED and vb.selected == order[1]
        assert not va.layers["trees"].visible and vb.layers["trees"].visible
        # back to the shared style: A's own clouds go, the shared ones show again
        app.style_points(colour_by="trajectory", point_size=app.scene.point_size, client=a)
        assert va.clouds == {}
        s.decide(order[0], Decision.UNDECIDED)
        assert s.wait_idle(300)


def test_timeline_is_per_browser(app):  # noqa: F811
    """A scrubs its timeline (its slider's new value, as its browser sends it); B's stays:
    B's pose marker, live scan and panel still show keyframe 0."""
    from viser import _messages

    with Browsers(app, 2) as browsers:
        a, b = browsers.client(0), browsers.client(1)
        until(lambda: a.client_id in app._views and b.client_id in app._views)
        va, vb = app._views[a.client_id], app._views[b.client_id]
        until(lambda: "keyframe 0/" in va.g.time_info.content and "keyframe 0/" in vb.g.time_info.content, what="both timelines")
        k = len(app.result.frontend) // 2
        browsers.send(0, _messages.GuiUpdateMessage(va.g.time._impl.uuid, {"value": k}))  # A drags its slider
        until(lambda: va.keyframe == k and f"keyframe {k}/" in va.g.time_info.content, what="A's timeline")
        poses = app.session.solution.poses
        np.testing.assert_allclose(va.timeline["timeline/pose"].position[:2], poses[k, :2], atol=1e-4)
        assert vb.keyframe == 0 and int(vb.g.time.value) == 0 and "keyframe 0/" in vb.g.time_info.content
        np.testing.assert_allclose(vb.timeline["timeline/pose"].position[:2], poses[0, :2], atol=1e-4)
        assert not np.allclose(poses[k, :2], poses[0, :2])
        # A's live scan is A's keyframe's; the Edit tab's "Timeline pose as From / To" reads the pressing browser's
        assert not np.array_equal(va.timeline["timeline/scan"].points, vb.timeline["timeline/scan"].points)
        assert app.timeline_keyframe(a) == k and app.timeline_keyframe(b) == 0
        # the programmatic view moves neither
        app.show_time(3)
        assert va.keyframe == k and vb.keyframe == 0 and app._views[None].keyframe == 3
