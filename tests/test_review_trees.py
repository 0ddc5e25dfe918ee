"""The reviewer merges two trees that are one stem and splits a wrong merge: persisted in the
review database, undoable, restored on restart, re-applied to a re-run whose landmarks are
numbered otherwise, and an honest graph change (a tie between the two landmark positions,
re-optimized) that the tree inventory (trees.csv's rows) follows.

On the small simulated forest of ``synthetic.maps`` with a drifting odometry and the loop
closure left out: each tree is two landmarks, one per lap."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic.maps import World, corrupt, make_world

from mapreview.backend.graph import stem_labels
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig, MapsConfig
from mapreview.geometry import relative
from mapreview.maps import project_scans, tree_inventory
from mapreview.review.session import ReviewSession
from mapreview.review.store import (
    ReviewStore,
    is_landmark_key,
    is_link_key,
    is_loop_key,
    is_odometry_key,
    link_key,
)
from mapreview.types import Decision

MAPS = MapsConfig()
BACKEND = BackendConfig(landmark_gating=False)


@pytest.fixture(scope="module")
def world() -> World:
    w = make_world(seed=5)
    drift = corrupt(w.truth_poses, seed=2, trans_m=0.02, yaw_rad=0.003)
    g = w.graph
    graph = replace(g, initial=drift, odom_rel=relative(drift[:-1], drift[1:]), loops=())
    return replace(w, graph=graph, frontend=replace(w.frontend, poses=drift, odom_rel=graph.odom_rel))


def _session(world: World, db, graph=None) -> ReviewSession:
    graph = graph if graph is not None else world.graph
    return ReviewSession(graph, GlobalSolver(graph, BACKEND), ReviewStore(db), background=False)


def _inventory(world: World, s: ReviewSession):
    cloud = project_scans(world.flight, world.frontend, s.solution.poses, trajectory="global", config=MAPS)
    return tree_inventory(s.graph, s.solution, cloud, config=MAPS)


def _row(inv, landmark: int) -> int:
    return next(k for k, ids in enumerate(inv.landmark_ids) if landmark in ids)


def _pair(world: World, inv) -> tuple[int, int, int]:
    """The true tree whose two landmarks are furthest apart (the drift's worst duplicate): its
    index and its two landmarks."""
    g = world.graph
    owner = np.argmin(np.hypot(*(g.landmark_xy[:, None, :] - world.tree_xy[None]).transpose(2, 0, 1)), axis=1)
    best = None
    for t in range(len(world.tree_xy)):
        lms = np.flatnonzero(owner == t)
        if len(lms) == 2:
            gap = float(np.hypot(*(inv.xy_m[_row(inv, int(lms[0]))] - inv.xy_m[_row(inv, int(lms[1]))])))
            if best is None or gap > best[0]:
                best = (gap, t, int(lms[0]), int(lms[1]))
    assert best is not None
    return best[1], best[2], best[3]


def test_store_keys_of_links_are_no_other_kind() -> None:
    k = link_key(7)
    assert is_link_key(k) and not is_landmark_key(k) and not is_loop_key(k) and not is_odometry_key(k)


def test_a_split_keeps_its_landmark_apart_from_the_whole_stem() -> None:
    # ties a-b, b-c, a-c: one stem of three; c split from a leaves a-b, and c alone
    ties = [(0, 1), (1, 2), (0, 2)]
    assert stem_labels(3, ties).tolist() == [0, 0, 0]
    assert stem_labels(3, ties, {(0, 2): Decision.REJECTED}).tolist() == [0, 0, 2]
    # a merge joins what no tie does; it wins over a split between the same two
    assert stem_labels(4, ties, {(2, 3): Decision.ACCEPTED}).tolist() == [0, 0, 0, 0]
    assert stem_labels(2, [], {(0, 1): Decision.ACCEPTED}).tolist() == [0, 0]


def test_merge_split_undo_redo_restart_and_rerun(world: World, tmp_path) -> None:
    db = tmp_path / "review.sqlite"
    s = _session(world, db)
    inv0 = _inventory(world, s)
    n0 = len(inv0)
    assert n0 == len(world.graph.landmark_xy)  # no loop: every landmark is a row
    tree, a, b = _pair(world, inv0)
    true = world.tree_xy[tree]
    err_a = float(np.hypot(*(inv0.xy_m[_row(inv0, a)] - true)))
    err_b = float(np.hypot(*(inv0.xy_m[_row(inv0, b)] - true)))
    ate0 = float(np.sqrt(np.mean(np.sum((s.solution.poses[:, :2] - world.truth_poses[:, :2]) ** 2, axis=1))))

    ev = s.merge_landmarks([a], [b], client="A")
    assert ev is not None and ev.client == "A" and s.landmark_links == {(min(a, b), max(a, b)): Decision.ACCEPTED}
    sol = s.solution
    # a graph change: the two landmark positions are tied as one, re-optimized
    assert float(np.hypot(*(sol.landmark_xy[a] - sol.landmark_xy[b]))) < 0.02
    assert sol.landmark_stem[a] == sol.landmark_stem[b]
    inv1 = _inventory(world, s)
    assert len(inv1) == n0 - 1
    k = _row(inv1, a)
    assert sorted(inv1.landmark_ids[k].tolist()) == sorted([a, b])
    err_m = float(np.hypot(*(inv1.xy_m[k] - true)))
    ate1 = float(np.sqrt(np.mean(np.sum((sol.poses[:, :2] - world.truth_poses[:, :2]) ** 2, axis=1))))
    print(f"tree {tree} (landmarks {a}, {b}): centre to the true stem {err_a * 100:.2f} / {err_b * 100:.2f} cm as two trees, "
          f"{err_m * 100:.2f} cm merged; trajectory ATE {ate0:.3f} -> {ate1:.3f} m; rows {n0} -> {len(inv1)}")
    # one stem, one estimate: the merged centre is where the better anchored pass put it
    # (within 1 cm of the nearer part; not closer to the truth than both, see README)
    assert err_m <= max(err_a, err_b) + 0.01 and min(abs(err_m - err_a), abs(err_m - err_b)) < 0.01

    # a repeated merge saves nothing
    assert s.merge_landmarks([a], [b]) is None
    # split: two rows again, and the tie is out of the solve
    ev = s.split_landmark(b, [a, b], client="B")
    assert ev is not None and ev.decision is Decision.REJECTED and ev.client == "B"
    inv2 = _inventory(world, s)
    assert len(inv2) == n0 and _row(inv2, a) != _row(inv2, b)
    assert float(np.hypot(*(s.solution.landmark_xy[a] - s.solution.landmark_xy[b]))) > 0.02
    # undo the split: merged again; undo the merge: apart; redo: merged
    s.undo(client="A")
    assert len(_inventory(world, s)) == n0 - 1
    s.undo(client="A")
    assert len(_inventory(world, s)) == n0 and s.landmark_links == {}
    s.redo(client="A")
    assert len(_inventory(world, s)) == n0 - 1
    hist = s.history()
    assert [e.kind for e in hist] == ["decide", "decide", "undo", "undo", "redo"]
    assert all(s.link_of_event(e) is not None for e in hist)
    assert s.store.check() == []
    s.store.close()

    # restart: the merge is restored
    s2 = _session(world, db)
    assert s2.landmark_links == {(min(a, b), max(a, b)): Decision.ACCEPTED}
    assert len(_inventory(world, s2)) == n0 - 1
    # merging the two again after a split takes that split back (one event, no new link)
    s2.split_landmark(a, [a, b])
    assert len(_inventory(world, s2)) == n0
    links_before = len(s2.store.landmark_links())
    s2.merge_landmarks([a], [b])
    assert len(s2.store.landmark_links()) == links_before and len(_inventory(world, s2)) == n0 - 1
    s2.store.close()

    # a re-run that numbers the landmarks otherwise: matched by their observation stamps
    g = world.graph
    n = len(g.landmark_xy)
    perm = np.random.default_rng(0).permutation(n)  # old index -> new index
    inv_perm = np.argsort(perm)
    rerun = replace(g, landmark_xy=g.landmark_xy[inv_perm], landmark_radius_m=g.landmark_radius_m[inv_perm], obs_landmark=perm[g.obs_landmark])
    s3 = _session(world, db, rerun)
    pa, pb = int(perm[a]), int(perm[b])
    assert s3.landmark_links == {(min(pa, pb), max(pa, pb)): Decision.ACCEPTED}
    inv3 = tree_inventory(rerun, s3.solution)
    assert len(inv3) == n0 - 1 and sorted(inv3.landmark_ids[_row(inv3, pa)].tolist()) == sorted([pa, pb])
    s3.store.close()


def test_merging_duplicate_trees_on_the_sample_log(forest_log, tmp_path) -> None:
    """On ``forest_loop.mcap`` reviewed with loop detection off (each pass over a tree is a
    landmark of its own): the 20 true stems listed twice whose two rows are furthest apart,
    merged one at a time (undone after each). Distances are to the simulator's true stems."""
    from mapreview.config import Config
    from mapreview.geometry import compose, inverse, transform_points
    from mapreview.maps.metrics import truth_at
    from mapreview.pipeline import run

    cfg = Config().with_overrides("backend", loop_min_separation_s=1e6)
    r = run([forest_log], cfg, cache_dir=tmp_path / "cache")
    truth = truth_at(r.flight, r.frontend.stamp_ns)
    true_xy = transform_points(compose(r.frontend.poses[0], inverse(truth[0])), r.flight.truth_trees.xy_m)
    s = ReviewSession(r.graph, r.solver, ReviewStore(tmp_path / "review.sqlite"), solution=r.solutions["global"], background=False)

    def inventory():
        cloud = project_scans(r.flight, r.frontend, s.solution.poses, trajectory="global", config=cfg.maps)
        return tree_inventory(s.graph, s.solution, cloud, config=cfg.maps)

    inv0 = inventory()
    d = np.hypot(*(inv0.xy_m[:, None, :] - true_xy[None]).transpose(2, 0, 1))
    owner, err = d.argmin(1), d.min(1)
    pairs = []
    for t in np.unique(owner[err < 0.3]):
        rows = sorted(np.flatnonzero((owner == t) & (err < 0.3)).tolist(), key=lambda k: -int(inv0.n_obs[k]))
        if len(rows) >= 2:
            pairs.append((float(np.hypot(*(inv0.xy_m[rows[0]] - inv0.xy_m[rows[1]]))), int(t), rows[0], rows[1]))
    pairs = sorted(pairs, reverse=True)[:20]
    assert len(pairs) == 20
    figures = []
    for gap, t, ra, rb in pairs:
        a, b = inv0.landmark_ids[ra].tolist(), inv0.landmark_ids[rb].tolist()
        s.merge_landmarks(a, b)
        inv = inventory()
        assert len(inv) == len(inv0) - 1
        merged = float(np.hypot(*(inv.xy_m[_row(inv, a[0])] - true_xy[t])))
        figures.append((err[ra], err[rb], merged))
        print(f"rows {ra} + {rb}, {gap * 100:.1f} cm apart: {err[ra] * 100:.2f} / {err[rb] * 100:.2f} cm from the true stem -> {merged * 100:.2f} cm merged")
        s.undo()
    f = np.array(figures)
    better, worse = np.minimum(f[:, 0], f[:, 1]), np.maximum(f[:, 0], f[:, 1])
    n_both, n_worse = int(np.sum(f[:, 2] < better)), int(np.sum(f[:, 2] < worse))
    print(f"merged closer than both parts {n_both}/20, than the worse part {n_worse}/20; median: better part {np.median(better) * 100:.2f} cm, "
          f"worse part {np.median(worse) * 100:.2f} cm, merged {np.median(f[:, 2]) * 100:.2f} cm")
    assert n_worse >= 18 and n_both >= 10
    assert np.median(f[:, 2]) < np.median(better)
    assert len(inventory()) == len(inv0) and s.landmark_links == {}
