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
