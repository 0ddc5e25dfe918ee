"""The scans drawn on the reviewed trajectory follow each new solution: read back from the
scene's own handles (each chunk's points through its frame's pose, as the browser composes
them) and compared with the scans projected on the solution's keyframe poses.

The 3D view draws a layer's scans as one world-frame cloud (the default) or in chunks of
keyframes, each in the frame of one of its keyframes (mapreview.web.scene.SCAN_CHUNK_KEYFRAMES);
then a re-optimization moves the frames and sends again only the chunks that changed shape by
more than CHUNK_TOLERANCE_M."""

from __future__ import annotations

import numpy as np
import pytest

from mapreview.geometry import compose, transform_points, wrap_angle
from mapreview.types import Decision
from mapreview.web import scene as scene_mod
from mapreview.web.scene import CHUNK_TOLERANCE_M, MAX_LAYER_POINTS, MapScene


def _drawn_on(poses: np.ndarray, scans_body: np.ndarray, z_m: np.ndarray) -> np.ndarray:
    """The display points of scans on ``poses``: every valid return, world frame, subsampled by
    the layer's stride (the order of ``project_scans``)."""
    kf, beam = np.nonzero(np.isfinite(scans_body).all(-1))
    step = max(1, int(np.ceil(len(kf) / MAX_LAYER_POINTS)))
    kf, beam = kf[::step], beam[::step]
    xy = np.vstack([transform_points(poses[k], scans_body[k, b][None]) for k, b in zip(kf, beam, strict=True)]) if len(kf) else np.zeros((0, 2))
    return np.column_stack([xy, z_m[kf]])


def test_chunks_follow_new_poses_and_only_reshaped_ones_are_sent_again(server, monkeypatch):
    monkeypatch.setattr(scene_mod, "SCAN_CHUNK_KEYFRAMES", 20)  # five chunks
    rng = np.random.default_rng(3)
    k, b = 95, 40
    ang = np.linspace(-2.0, 2.0, b)
    r = rng.uniform(2.0, 25.0, (k, b))
    r[rng.random((k, b)) < 0.2] = np.nan  # beams without a return
    scans = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    z = 1.5 + 0.01 * np.arange(k)
    steps = np.tile([0.5, 0.0, 0.02], (k, 1))
    poses = np.zeros((k, 3))
    for i in range(1, k):
        poses[i] = compose(poses[i - 1], steps[i])
    scene = MapScene(server, np.arange(k) * 10**8, z)
    scene.scans("global", poses, scans, z)
    layer = scene._layers["global"]
    assert len(layer.chunks) == 5
    drawn = scene._handles["points/global"]
    np.testing.assert_allclose(drawn.points, _drawn_on(poses, scans, z), atol=1e-4)
    versions = [ch.version for ch in layer.chunks]

    # the whole map moved rigidly: only frames move, no chunk is sent again
    shifted = compose(np.array([3.0, -2.0, 0.4]), poses)
    scene.scans("global", shifted, scans, z)
    assert [ch.version for ch in layer.chunks] == versions
    np.testing.assert_allclose(drawn.points, _drawn_on(shifted, scans, z), atol=1e-3)

    # one odometry step changed (a bend after keyframe 50): the chunk holding it changes shape
    # and is sent again, the others only move
    bent = steps.copy()
    bent[50] = [0.5, 0.3, 0.15]
    for i in range(1, k):
        shifted[i] = compose(shifted[i - 1], bent[i])
    scene.scans("global", shifted, scans, z)
    changed = [c for c, ch in enumerate(layer.chunks) if ch.version != versions[c]]
    holding = [c for c, ch in enumerate(layer.chunks) if ch.first < 50 < ch.first + ch.count or ch.first == 50]
    assert changed == holding
    err = np.hypot(*(drawn.points[:, :2] - _drawn_on(shifted, scans, z)[:, :2]).T)
    assert err.max() <= CHUNK_TOLERANCE_M + 1e-4, err.max()


def test_one_cloud_in_the_world_frame_when_chunking_is_off(server, monkeypatch):
    monkeypatch.setattr(scene_mod, "SCAN_CHUNK_KEYFRAMES", 0)
    ang = np.linspace(-1.0, 1.0, 10)
    scans = np.stack([5 * np.cos(ang), 5 * np.sin(ang)], -1)[None].repeat(30, 0)
    poses = np.column_stack([np.arange(30.0), np.zeros(30), np.zeros(30)])
    z = np.full(30, 2.0)
    scene = MapScene(server, np.arange(30), z)
    scene.scans("global", poses, scans, z)
    assert len(scene._layers["global"].chunks) == 1 and scene._layers["global"].chunks[0].frame is None
    poses[:, 1] += 1.0
    scene.scans("global", poses, scans, z)
    np.testing.assert_allclose(scene._handles["points/global"].points, _drawn_on(poses, scans, z), atol=1e-4)


@pytest.mark.parametrize("chunk", [0, 100])
def test_reviewed_scans_follow_a_decision(app, monkeypatch, chunk):  # noqa: F811
    from webtools import Browsers, until

    from mapreview.maps.project import laser_in_body, project_scans

    # decisions move this log's keyframes by millimetres (the trees hold the map): a tolerance
    # below that, so the chunks must be sent again and the check compares real changes
    tol = 1e-3
    monkeypatch.setattr(scene_mod, "SCAN_CHUNK_KEYFRAMES", chunk)  # the next solve draws the layer so
    monkeypatch.setattr(scene_mod, "CHUNK_TOLERANCE_M", tol)
    monkeypatch.setattr(scene_mod, "MOVE_EPS_M", 1e-4)
    s = app.session
    r = app.result
    with Browsers(app, 1):
        (a,) = list(app.server.get_clients().values())
        until(lambda: a.client_id in app._views)
        app.style_points(colour_by="height", client=a)  # this browser draws its own clouds
        view = app._views[a.client_id]
        before = s.solution.poses.copy()
        decided = []
        for loop_id in list(app._suspicion_order):  # reject loops until the map changes visibly
            redrawn = getattr(app, "last_redraw_s", None)
            app.decide(loop_id, Decision.REJECTED)
            decided.append(loop_id)
            assert s.wait_idle(300)
            until(lambda r0=redrawn: getattr(app, "last_redraw_s", None) is not r0 and s.up_to_date, 300, "the redraw after the solve")
            d = s.solution.poses - before
            moved = float(np.max(np.hypot(d[:, 0], d[:, 1]) + np.abs(wrap_angle(d[:, 2])) * 20.0))  # a return 20 m away
            if moved > 5 * tol:
                break
        sol = s.solution
        print(f"{len(decided)} loop(s) rejected moved the reviewed scans 20 m from their keyframes by up to {moved * 1000:.1f} mm")
        assert moved > 5 * tol  # the map changed, or the check says nothing
        assert len(app.scene._layers["global"].chunks) == (1 if chunk == 0 else int(np.ceil(len(r.frontend) / chunk)))
        full = project_scans(r.flight, r.frontend, sol.poses, trajectory="global")
        step = max(1, int(np.ceil(len(full) / MAX_LAYER_POINTS)))
        expect = full.xyz_m[::step].astype(float)
        shared = app.scene._handles["points/global"].points
        own = view.clouds["global"].points
        assert shared.shape == own.shape == expect.shape
        err = np.hypot(*(shared[:, :2] - expect[:, :2]).T)
        old = project_scans(r.flight, r.frontend, before, trajectory="global").xyz_m[::step].astype(float)
        err_old = np.hypot(*(shared[:, :2] - old[:, :2]).T)
        print(f"drawn scans vs projected on the new poses: max {err.max() * 1000:.2f} mm, median {np.median(err) * 1000:.3f} mm; "
              f"vs the poses before: max {err_old.max() * 1000:.1f} mm")
        assert err.max() <= tol + 1e-4
        assert err_old.max() > 2 * tol  # they moved with the solution
        np.testing.assert_allclose(shared[:, 2], expect[:, 2], atol=1e-4)
        assert laser_in_body(r.flight)[1] == pytest.approx(float(np.median(expect[:, 2] - r.frontend.z_m[full.keyframe[::step]])), abs=1e-4)
        np.testing.assert_allclose(own, shared, atol=1e-4)  # the browser's own clouds sit in the same frames
        for loop_id in decided:
            s.decide(loop_id, Decision.UNDECIDED)
        assert s.wait_idle(300)
