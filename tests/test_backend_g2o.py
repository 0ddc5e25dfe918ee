"""g2o import/export: round trip, interoperability with GTSAM's reader, malformed input."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from synthetic.graphs import false_loops, synthetic_flight

from mapreview.backend import build_graph
from mapreview.backend.g2o import read_g2o, write_g2o
from mapreview.backend.graph import with_loops
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig
from mapreview.errors import LogError
from mapreview.geometry import relative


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


# ---- files without vertices, TORO's format ---------------------------------------------------

GTSAM_DATA = Path(gtsam.findExampleDataFile("w10000")).parent
# the objective is compared without the odometry Huber, as GTSAM's reference has none
PLAIN = BackendConfig(robust="none", global_init="frontend", odom_huber_k=0.0)

SQUARE_POSES = np.array(
    [[0, 0, 0], [2, 0, np.pi / 2], [2, 2, np.pi], [0, 2, -np.pi / 2], [0, 0, 0], [2, 0, np.pi / 2]]
)


def _square_edges(noise_seed: int = 0) -> list[tuple[int, int, np.ndarray]]:
    """Odometry around a 2 m square twice-ish, plus two loops; measurements a little noisy so
    that the optimum has a non-zero objective."""
    rng = np.random.default_rng(noise_seed)
    pairs = [(k, k + 1) for k in range(5)] + [(4, 0), (5, 1), (3, 0)]
    return [
        (i, j, relative(SQUARE_POSES[i], SQUARE_POSES[j]) + rng.normal(0, 0.02, 3))
        for i, j in pairs
    ]


def _g2o_text(edges, info_g2o, vertices: np.ndarray | None = None, tag="EDGE_SE2", toro=False):
    lines = []
    if vertices is not None:
        lines += [f"VERTEX_SE2 {k} {x} {y} {t}" for k, (x, y, t) in enumerate(vertices)]
    i11, i12, i13, i22, i23, i33 = info_g2o
    info = (i11, i12, i22, i33, i13, i23) if toro else info_g2o
    for i, j, m in edges:
        lines.append(
            f"{tag} {i} {j} {m[0]:.17g} {m[1]:.17g} {m[2]:.17g} " + " ".join(map(str, info))
        )
    return "\n".join(lines) + "\n"


def _gtsam_objective(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(200)
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    return float(graph.error(gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()))


INFO = (100.0, 5.0, 3.0, 80.0, -2.0, 500.0)  # g2o's order, not diagonal


def test_edge_only_file_is_initialised_along_the_odometry_chain(tmp_path):
    edges = _square_edges()
    with_v = tmp_path / "with_vertices.g2o"
    with_v.write_text(_g2o_text(edges, INFO, SQUARE_POSES))
    only_e = tmp_path / "edges.g2o"
    only_e.write_text(_g2o_text(edges, INFO))
    g = read_g2o(only_e)
    assert any("odometry chain" in n for n in g.notes)
    assert read_g2o(with_v).notes == ()
    # the chain composed from pose 0 is what GTSAM's reader makes of the same file
    _, values = gtsam.readG2o(str(only_e), False)
    np.testing.assert_allclose(g.initial, gtsam.utilities.extractPose2(values), atol=1e-9)
    for k in range(5):
        np.testing.assert_allclose(
            relative(g.initial[k], g.initial[k + 1]), g.odom_rel[k], atol=1e-12
        )
    # the same optimum as the file with vertices, and as GTSAM's
    e_with = GlobalSolver(read_g2o(with_v), PLAIN).solve().final_error
    e_only = GlobalSolver(g, PLAIN).solve().final_error
    assert e_with > 1e-3
    np.testing.assert_allclose(e_only, e_with, rtol=1e-6)
    np.testing.assert_allclose(
        e_with, _gtsam_objective(*gtsam.readG2o(str(with_v), False)), rtol=1e-6
    )


def test_broken_chain_uses_a_spanning_tree(tmp_path):
    edges = [e for e in _square_edges() if (e[0], e[1]) != (2, 3)]  # no odometry 2 -> 3
    path = tmp_path / "broken.g2o"
    path.write_text(_g2o_text(edges, INFO))
    g = read_g2o(path)
    (note,) = g.notes
    assert "1 gaps" in note and "spanning tree" in note and "1 loop edges" in note
    assert list(g.odom_from) == [0, 1, 3, 4]
    # every odometry edge is in the tree, so the initial estimate honours it exactly
    for a, rel in zip(g.odom_from, g.odom_rel, strict=True):
        np.testing.assert_allclose(relative(g.initial[a], g.initial[a + 1]), rel, atol=1e-12)
    with_v = tmp_path / "broken_with_vertices.g2o"
    with_v.write_text(_g2o_text(edges, INFO, SQUARE_POSES))
    e_with = GlobalSolver(read_g2o(with_v), PLAIN).solve().final_error
    np.testing.assert_allclose(GlobalSolver(g, PLAIN).solve().final_error, e_with, rtol=1e-6)


def test_unconnected_parts_are_said(tmp_path):
    edges = [(0, 1, np.array([1.0, 0, 0])), (2, 3, np.array([1.0, 0, 0]))]
    path = tmp_path / "two_parts.g2o"
    path.write_text(_g2o_text(edges, INFO))
    g = read_g2o(path)
    assert "2 unconnected parts" in g.notes[0]
    np.testing.assert_allclose(g.initial, [[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]])


def test_edge_only_landmarks_start_at_their_first_observation(tmp_path):
    text = _g2o_text([(0, 1, np.array([1.0, 0, np.pi / 2]))], INFO)
    text += "EDGE_SE2_XY 1 7 2 0 100 0 100\nEDGE_SE2_XY 0 7 1 2 100 0 100\n"
    path = tmp_path / "lm.g2o"
    path.write_text(text)
    g = read_g2o(path)
    np.testing.assert_allclose(g.landmark_xy, [[1.0, 2.0]], atol=1e-12)  # from pose 1, seen first
    np.testing.assert_array_equal(g.obs_landmark, [0, 0])
    assert any("VERTEX_XY" in n for n in g.notes)


def test_toro_edge2_information_order(tmp_path):
    edges = _square_edges()
    toro = tmp_path / "square.graph"
    toro.write_text(
        _g2o_text(edges, INFO, SQUARE_POSES, tag="EDGE2", toro=True).replace(
            "VERTEX_SE2", "VERTEX2"
        )
    )
    g2o = tmp_path / "square.g2o"
    g2o.write_text(_g2o_text(edges, INFO, SQUARE_POSES))
    a, b = read_g2o(toro), read_g2o(g2o)
    assert a.notes == ()
    np.testing.assert_allclose(a.initial, b.initial)
    np.testing.assert_allclose(a.odom_cov, b.odom_cov, rtol=1e-12)
    np.testing.assert_allclose([lp.cov for lp in a.loops], [lp.cov for lp in b.loops], rtol=1e-12)
    # GTSAM's TORO reading of the same lines gives the same covariances
    graph, _ = gtsam.load2D(str(toro), smart=False, noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    ref = [graph.at(k).noiseModel().covariance() for k in range(graph.size())]
    np.testing.assert_allclose(ref[:5], a.odom_cov, rtol=1e-9)
    # a TORO file without its vertices reads too
    edges_only = tmp_path / "square_edges.graph"
    edges_only.write_text(_g2o_text(edges, INFO, tag="EDGE2", toro=True))
    e_only = GlobalSolver(read_g2o(edges_only), PLAIN).solve().final_error
    np.testing.assert_allclose(e_only, GlobalSolver(b, PLAIN).solve().final_error, rtol=1e-6)


def test_edge2_in_g2o_order_is_read_as_such_and_said(tmp_path):
    # like GTSAM's w20000.txt: "3.16 0 0 3.16 0 5" is singular in TORO's order
    info = (3.16, 0.0, 0.0, 3.16, 0.0, 5.0)
    path = tmp_path / "g2o_order.graph"
    path.write_text(_g2o_text(_square_edges(), info, tag="EDGE2"))
    g = read_g2o(path)
    assert any("g2o's order" in n for n in g.notes)
    np.testing.assert_allclose(g.odom_cov[0], np.diag([1 / 3.16, 1 / 3.16, 1 / 5.0]), rtol=1e-12)


def test_edge2_positive_in_neither_order_names_the_line(tmp_path):
    path = tmp_path / "bad.graph"
    path.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\n\nEDGE2 0 1 1 0 0 1 0 0 0 0 0\n")
    with pytest.raises(
        LogError, match=r"line 4: information matrix is not positive definite \(EDGE2"
    ):
        read_g2o(path)


def test_blanks_tabs_equiv_and_skipped_tags(tmp_path):
    path = tmp_path / "mixed.graph"
    path.write_text(
        "  VERTEX2 0 0 0 0\nVERTEX2\t1\t1\t0\t0\n\n"
        "EDGE2 0 1 1 0 0 1 0 1 1 0 0\nEQUIV 1 0\nBR 0 5 0.1 3 0.03 0.1\n"
    )
    g = read_g2o(path)
    assert g.n_poses == 2 and len(g.odom_rel) == 1
    assert any("EQUIV" in n for n in g.notes) and any("BR" in n for n in g.notes)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n",
            "line 2: EDGE_SE2 from a pose to itself",
        ),
        ("EDGE2 0 1 1 0 0 1 0 1 1 0\n", "line 1: EDGE2 needs 11 fields, found 10"),
        (
            "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2.5 1 0 0 1 0 0 1 0 1\n",
            "line 2: EDGE_SE2: vertex ids must be integers",
        ),
        ("EDGE_SE2 0 1 1 0 nan 1 0 0 1 0 1\n", "line 1: EDGE_SE2: non-finite value"),
        ("VERTEX_XY 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n", "line 2: EDGE_SE2 refers to vertex"),
        ("EDGE3 0 1 0 0 0 0 0 0\n", "line 1: EDGE3 is a 3D element"),
    ],
)
def test_malformed_edge_only_files(tmp_path, text, match):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(LogError, match=match):
        read_g2o(path)


def _strip_vertices(src: Path, dst: Path) -> None:
    keep = [ln for ln in src.read_text().splitlines() if not ln.lstrip().startswith("VERTEX")]
    dst.write_text("\n".join(keep) + "\n")


@pytest.mark.parametrize(
    "name",
    [
        "w100.graph",  # TORO order, EQUIV lines
        "w100_30.g2o",  # TORO tags, g2o's order
        "noisyToyGraph.txt",
        "pose2example.txt",
        "example.graph",  # TORO, BR lines skipped
        "cityTrees_reduced_1k.g2o",  # edges only already, LANDMARK2 lines skipped
        "w10000.graph",  # 10k poses, 54k loops
    ],
)
def test_gtsam_shipped_graphs_without_their_vertices(tmp_path, name):
    src = GTSAM_DATA / name
    if not src.exists():
        pytest.skip(f"GTSAM ships no {name} here")
    stripped = tmp_path / ("edges_" + name)
    _strip_vertices(src, stripped)
    full, edges = read_g2o(src), read_g2o(stripped)
    assert edges.n_poses == full.n_poses and len(edges.loops) == len(full.loops)
    assert any("VERTEX_SE2" in n for n in edges.notes)
    np.testing.assert_allclose(edges.odom_cov, full.odom_cov, rtol=1e-12)
    e_full = GlobalSolver(full, PLAIN).solve().final_error
    e_edges = GlobalSolver(edges, PLAIN).solve().final_error
    np.testing.assert_allclose(e_edges, e_full, rtol=1e-5, atol=1e-12)
    # GTSAM's own reading of the file (TORO's order through load2D) reaches the same optimum
    toro = "EDGE2" in src.read_text() and not any("g2o's order" in n for n in full.notes)
    fmt = gtsam.NoiseFormat.NoiseFormatTORO if toro else gtsam.NoiseFormat.NoiseFormatG2O
    if name == "w10000.graph":
        return  # GTSAM's plain LM from the file's vertices takes long; ours is compared above
    if any("BR lines" in n for n in full.notes):
        return  # GTSAM adds the bearing-range lines as factors; mapreview skips them
    graph, values = gtsam.load2D(str(src), noiseFormat=fmt)
    np.testing.assert_allclose(_gtsam_objective(graph, values), e_full, rtol=1e-5, atol=1e-12)


def test_gtsam_w100_with_a_broken_chain_and_no_vertices(tmp_path):
    src = GTSAM_DATA / "w100.graph"
    if not src.exists():
        pytest.skip("GTSAM ships no w100.graph here")
    keep = []
    for line in src.read_text().splitlines():  # drop every odometry edge k -> k+1 with k % 20 == 19
        f = line.split()
        if (
            f[0] == "EDGE2"
            and abs(int(f[1]) - int(f[2])) == 1
            and min(int(f[1]), int(f[2])) % 20 == 19
        ):
            continue
        keep.append(line)
    full = tmp_path / "broken.graph"
    full.write_text("\n".join(keep) + "\n")
    edges = tmp_path / "broken_edges.graph"
    _strip_vertices(full, edges)
    g = read_g2o(edges)
    assert any("4 gaps" in n and "spanning tree" in n for n in g.notes)
    e_full = GlobalSolver(read_g2o(full), PLAIN).solve().final_error
    np.testing.assert_allclose(GlobalSolver(g, PLAIN).solve().final_error, e_full, rtol=1e-6)
