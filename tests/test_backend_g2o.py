"""g2o import/export: round trip, interoperability with GTSAM's reader, malformed input."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from mapreview.backend import build_graph
from mapreview.backend.g2o import read_g2o, write_g2o
from mapreview.backend.graph import with_loops
from mapreview.backend.solver import GlobalSolver
from mapreview.backend.synthetic import false_loops, synthetic_flight
from mapreview.errors import LogError


@pytest.fixture(scope="module")
def graph():
    f = synthetic_flight(4, n_keyframes=120, duration_s=150.0)
    g = build_graph(f.frontend)
    return with_loops(g, g.loops + false_loops(g, 0.2, np.random.default_rng(0)))


def test_round_trip(graph, tmp_path):
    path = tmp_path / "graph.g2o"
    write_g2o(path, graph)
    back = read_g2o(path)
    for name in (
        "stamp_ns",
        "initial",
        "z_m",
        "odom_from",
        "odom_to",
        "odom_rel",
        "landmark_xy",
        "landmark_radius_m",
        "obs_pose",
        "obs_landmark",
        "obs_xy",
        "loop_landmark_ties",
    ):
        np.testing.assert_allclose(
            getattr(back, name), getattr(graph, name), rtol=1e-12, atol=1e-12, err_msg=name
        )
    np.testing.assert_allclose(back.odom_cov, graph.odom_cov, rtol=1e-9)
    np.testing.assert_allclose(back.obs_cov, graph.obs_cov, rtol=1e-9)
    assert len(back.loops) == len(graph.loops)
    for a, b in zip(back.loops, graph.loops, strict=True):
        assert (a.i, a.j, a.inliers, a.injected) == (b.i, b.j, b.inliers, b.injected)
        np.testing.assert_allclose(a.rel_pose, b.rel_pose, atol=1e-12)
        np.testing.assert_allclose(a.cov, b.cov, rtol=1e-9)
        np.testing.assert_allclose(a.odom_disagreement, b.odom_disagreement, atol=1e-9)
    # the same optimum from the file
    s1 = GlobalSolver(graph).solve()
    s2 = GlobalSolver(back).solve()
    np.testing.assert_allclose(s1.poses, s2.poses, atol=1e-6)


def test_solution_vertices_and_gtsam_reads_it(graph, tmp_path):
    sol = GlobalSolver(graph).solve()
    path = tmp_path / "solved.g2o"
    write_g2o(path, graph, sol)
    back = read_g2o(path)
    np.testing.assert_allclose(back.initial, sol.poses, atol=1e-12)
    g, values = gtsam.readG2o(str(path), False)
    poses = gtsam.utilities.extractPose2(values)
    np.testing.assert_allclose(poses[: graph.n_poses], sol.poses, atol=1e-9)
    n_edges = len(graph.odom_rel) + len(graph.loops)  # GTSAM skips EDGE_SE2_XY
    assert g.size() == n_edges


def test_foreign_file_without_extras(tmp_path):
    # a square written by another tool: no comments, a loop from 4 back to 1 (i > j)
    text = "\n".join(
        [
            "VERTEX_SE2 10 0 0 0",
            "VERTEX_SE2 11 2 0 0",
            "VERTEX_SE2 12 4 0 1.5708",
            "VERTEX_SE2 13 4 2 3.1416",
            "VERTEX_SE2 14 2 2 -1.5708",
            "EDGE_SE2 10 11 2 0 0 100 0 0 100 0 1000",
            "EDGE_SE2 11 12 2 0 1.5708 100 0 0 100 0 1000",
            "EDGE_SE2 12 13 2 0 1.5708 100 0 0 100 0 1000",
            "EDGE_SE2 13 14 2 0 1.5708 100 0 0 100 0 1000",
            "EDGE_SE2 14 11 2 0 1.5708 100 0 0 100 0 1000",
        ]
    )
    path = tmp_path / "square.g2o"
    path.write_text(text + "\n")
    g = read_g2o(path)
    assert g.n_poses == 5 and len(g.odom_rel) == 4 and len(g.loops) == 1
    lp = g.loops[0]
    assert (lp.i, lp.j) == (1, 4)
    sol = GlobalSolver(g).solve()
    np.testing.assert_allclose(sol.poses[4, :2], [2, 2], atol=1e-3)
    np.testing.assert_array_equal(np.diff(g.stamp_ns), np.full(4, 100_000_000))


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("EDGE_SE2 0 1 2 0 0 100 0 0 100 0", "line 3: EDGE_SE2 needs 11 fields"),
        ("EDGE_SE2 0 7 2 0 0 100 0 0 100 0 1000", "line 3: EDGE_SE2 refers to pose vertex 7"),
        (
            "EDGE_SE2 0 1 2 0 0 -100 0 0 100 0 1000",
            "line 3: information matrix is not positive definite",
        ),
        ("VERTEX_SE2 1 0 0 0", "line 3: vertex id 1 defined twice"),
        ("VERTEX_SE2 x 0 0 0", "line 3: VERTEX_SE2: id 'x'"),
        ("VERTEX_SE2 5 0 abc 0", "line 3: VERTEX_SE2: not a number"),
        ("EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1", "line 3: EDGE_SE3:QUAT is a 3D element"),
        ("FOO 1 2", "line 3: unknown tag 'FOO'"),
    ],
)
def test_malformed_input_names_file_and_line(tmp_path, line, match):
    path = tmp_path / "bad.g2o"
    path.write_text(f"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n{line}\n")
    with pytest.raises(LogError, match=match) as exc:
        read_g2o(path)
    assert str(path) in str(exc.value)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(LogError, match="cannot read"):
        read_g2o(tmp_path / "absent.g2o")
    empty = tmp_path / "empty.g2o"
    empty.write_text("# nothing\n")
    with pytest.raises(LogError, match="no VERTEX_SE2"):
        read_g2o(empty)
