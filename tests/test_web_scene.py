"""Scene layers on a real viser server (no browser): tree picking and the disc mesh."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mapreview.web.scene import MapScene, _disc_mesh


def test_disc_mesh_is_closed():
    v, f = _disc_mesh(0.25, segments=12)
    assert v.shape == (26, 3) and f.shape == (48, 3)
    assert np.ptp(v[:, 2]) == pytest.approx(0.25)
    # closed surface: every edge is shared by exactly two faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()


def test_click_picks_the_tree_under_the_ray(server):
    scene = MapScene(server, np.arange(3) * 10**8, np.full(3, 1.5))
    xy = np.array([[0.0, 0.0], [5.0, 2.0], [np.nan, 1.0], [-4.0, 7.0]])
    picked = []
    scene.trees(xy, np.array([0.2, 0.3, 0.1, 0.25]), on_click=picked.append)
    for target in (1, 3, 0):
        origin = np.array([xy[target, 0] + 1.0, xy[target, 1] - 6.0, 20.0])
        aim = np.array([xy[target, 0], xy[target, 1], 1.5])
        d = (aim - origin) / np.linalg.norm(aim - origin)
        scene._tree_clicked(SimpleNamespace(instance_index=None, ray_origin=origin, ray_direction=d), 1.5, picked.append)
    # instance indices count only the drawn (finite) trees: instance 2 is landmark 3
    scene._tree_clicked(SimpleNamespace(instance_index=2, ray_origin=None, ray_direction=None), 1.5, picked.append)
    assert picked == [1, 3, 0, 3]
