"""Loops verified by scan matching (mapreview.backend.scanloops): a robot driving two laps in
an asymmetric room with a drifting front-end closes loops whose relative poses are the true
ones; in a featureless corridor the same drive closes none (degenerate ICP information);
``backend.scan_loops`` is strict and ``auto`` follows the tree counts."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic.scans import room_walls

from mapreview import geometry as geo
from mapreview.backend import build_graph
from mapreview.backend.scanloops import detect_scan_loops, scan_loops_wanted
from mapreview.config import BackendConfig, Config
from mapreview.errors import ConfigError
from mapreview.types import FrontEnd, Matcher, TreeFeatures

K = 40  # two laps of 20 keyframes, 2 s apart


def _drive() -> tuple[np.ndarray, np.ndarray]:
    """True poses on a circle of 1 m around (0.5, -0.5), and the front-end's drifting copy."""
    a = np.linspace(0, 4 * np.pi, K, endpoint=False)
    truth = np.column_stack([0.5 + np.cos(a), -0.5 + np.sin(a), geo.wrap_angle(a + np.pi / 2)])
    k = np.arange(K)[:, None]
    drift = np.column_stack([0.012 * k[:, 0], -0.008 * k[:, 0], np.radians(0.15) * k[:, 0]])
    return truth, geo.compose(drift, truth)


def _frontend(poses: np.ndarray, n_trees: int = 0) -> FrontEnd:
    stamps = np.arange(K, dtype=np.int64) * 2_000_000_000
    feats = TreeFeatures.empty()
    if n_trees:
        feats = TreeFeatures(xy_m=np.zeros((n_trees, 2)), radius_m=np.full(n_trees, 0.1),
                             cov_xy=np.tile(np.eye(2) * 1e-4, (n_trees, 1, 1)), n_points=np.full(n_trees, 5),
                             beam_span=np.full(n_trees, 5))
    return FrontEnd(
        stamp_ns=stamps, scan_index=np.arange(K), poses=poses, z_m=np.zeros(K), features=(feats,) * K,
        odom_rel=geo.relative(poses[:-1], poses[1:]), odom_cov=np.tile(np.diag([1e-4, 1e-4, 1e-5]), (K - 1, 1, 1)),
        matcher=np.array([Matcher.FIRST.value] + [Matcher.ICP.value] * (K - 1)),
        inliers=np.full(K, 100), residual_m=np.full(K, 0.01), state_stamp_ns=stamps, state=np.zeros((K, 6)),
    )


def _scans(world: np.ndarray, truth: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Body-frame points of ``world`` within 8 m of each pose (no occlusion), with noise."""
    out = []
    for p in truth:
        body = geo.transform_points(geo.inverse(p), world)
        body = body[np.linalg.norm(body, axis=1) < 8.0]
        out.append(body + rng.normal(0, 0.005, body.shape))
    return out


def test_room_loops_have_the_true_relative_pose() -> None:
    rng = np.random.default_rng(1)
    truth, fe_poses = _drive()
    frontend = _frontend(fe_poses)
    loops = detect_scan_loops(frontend, _scans(room_walls(rng), truth, rng), BackendConfig())
    assert len(loops) >= 5
    for lp in loops:
        assert lp.j - lp.i >= 10 and lp.matches.shape == (0, 2) and lp.inliers > 0
        true_rel = geo.relative(truth[lp.i], truth[lp.j])
        assert np.hypot(*(lp.rel_pose[:2] - true_rel[:2])) < 0.05
        assert abs(geo.wrap_angle(lp.rel_pose[2] - true_rel[2])) < np.radians(1.0)
        # the front-end's relative pose drifted; the loop says by how much
        odom = geo.relative(fe_poses[lp.i], fe_poses[lp.j])
        np.testing.assert_allclose(lp.odom_disagreement[:2], (lp.rel_pose - odom)[:2], atol=1e-9)
        assert np.all(np.linalg.eigvalsh(lp.cov) > 0)


def test_corridor_closes_no_loop() -> None:
    rng = np.random.default_rng(2)
    truth, fe_poses = _drive()
    x = np.arange(-20, 20, 0.05)
    world = np.vstack([np.column_stack([x, np.full_like(x, -2.0)]), np.column_stack([x, np.full_like(x, 1.5)])])
    assert detect_scan_loops(_frontend(fe_poses), _scans(world, truth, rng), BackendConfig()) == ()


def test_scan_loops_option() -> None:
    _, fe_poses = _drive()
    assert scan_loops_wanted(_frontend(fe_poses, n_trees=0), BackendConfig(), 4)
    assert not scan_loops_wanted(_frontend(fe_poses, n_trees=6), BackendConfig(), 4)
    assert not scan_loops_wanted(_frontend(fe_poses, n_trees=0), BackendConfig(scan_loops="off"), 4)
    assert scan_loops_wanted(_frontend(fe_poses, n_trees=6), BackendConfig(scan_loops="on"), 4)
    with pytest.raises(ConfigError, match="scan_loops"):
        Config.from_dict({"backend": {"scan_loops": "sometimes"}})
    with pytest.raises(ConfigError, match="scan_loop_min_overlap"):
        Config.from_dict({"backend": {"scan_loop_min_overlap": 1.5}})
    # build_graph without scans finds no loop here (no trees); with them, the scan loops
    rng = np.random.default_rng(3)
    truth, _ = _drive()
    frontend = _frontend(fe_poses)
    assert build_graph(frontend, BackendConfig()).loops == ()
    graph = build_graph(frontend, BackendConfig(), scans=_scans(room_walls(rng), truth, rng))
    assert len(graph.loops) >= 5 and [lp.id for lp in graph.loops] == list(range(len(graph.loops)))
