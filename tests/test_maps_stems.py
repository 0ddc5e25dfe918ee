"""Inventory rows are stems: landmarks of one tree tied by a loop the solution keeps merge."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from synthetic.maps import World, make_world, with_poses

from mapreview.config import MapsConfig
from mapreview.maps import map_quality, project_scans, tree_inventory

CFG = MapsConfig()


@pytest.fixture(scope="module")
def world() -> World:
    return make_world(seed=5)


def _tied(world: World) -> tuple[World, int, int]:
    """The world with one tie on its loop: the two laps' landmarks of a tree both keyframes see."""
    g, lp = world.graph, world.graph.loops[0]
    seen_i = set(g.obs_landmark[g.obs_pose == lp.i].tolist())
    seen_j = set(g.obs_landmark[g.obs_pose == lp.j].tolist())
    owner = np.argmin(np.hypot(*(g.landmark_xy[:, None, :] - world.tree_xy[None]).transpose(2, 0, 1)), axis=1)
    a, b = next((a, b) for a in sorted(seen_i) for b in sorted(seen_j) if a != b and owner[a] == owner[b])
    ties = np.array([[lp.i, lp.j, a, b]], np.int64)
    return replace(world, graph=replace(g, loop_landmark_ties=ties)), a, b


def _between(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    t = float(np.dot(p - a, b - a) / np.dot(b - a, b - a))
    off = np.hypot(*(a + t * (b - a) - p))
    return 0.0 < t < 1.0 and off < 0.25 * np.hypot(*(b - a))


@pytest.mark.parametrize("with_cloud", [False, True])
def test_an_active_tie_makes_one_row_between_its_landmarks(world: World, with_cloud: bool) -> None:
    tied, a, b = _tied(world)
    fe, sol = with_poses(tied, tied.truth_poses, "truth")
    # the two passes disagree by 10 cm about the stem (what a tie exists to fix)
    lm = sol.landmark_xy.copy()
    lm[a] += [0.05, 0.0]
    lm[b] -= [0.05, 0.0]
    sol = replace(sol, landmark_xy=lm)
    cloud = project_scans(tied.flight, fe, tied.truth_poses, trajectory="truth") if with_cloud else None
    n = len(tied.graph.landmark_xy)

    inv = tree_inventory(tied.graph, sol, cloud, config=CFG)
    assert len(inv) == n - 1
    rows = [k for k, ids in enumerate(inv.landmark_ids) if a in ids]
    assert len(rows) == 1 and sorted(inv.landmark_ids[rows[0]].tolist()) == sorted([a, b])
    # every landmark is in exactly one row
    assert sorted(np.concatenate(inv.landmark_ids).tolist()) == list(range(n))
    k = rows[0]
    assert _between(inv.xy_m[k], lm[a], lm[b])
    obs = np.bincount(tied.graph.obs_landmark, minlength=n)
    assert inv.n_obs[k] == obs[a] + obs[b]
    assert int(inv.n_obs.sum()) == int(obs.sum())
    if with_cloud:
        # the pooled contour of both passes pins the true stem better than either landmark
        true = tied.tree_xy[np.argmin(np.hypot(*(tied.tree_xy - lm[a]).T))]
        assert np.hypot(*(inv.xy_m[k] - true)) < 0.02
        assert np.isfinite(inv.radius_std_m[k]) and np.isfinite(inv.contour_spread_m[k])
    else:
        assert np.all(np.isfinite(inv.xy_cov[k]))

    # the loop rejected (weight 0): the tie is out, the two landmarks are two rows again
    rejected = replace(sol, loop_weight=np.zeros(1))
    inv0 = tree_inventory(tied.graph, rejected, cloud, config=CFG)
    assert len(inv0) == n
    assert [ids.tolist() for ids in inv0.landmark_ids] == [[i] for i in range(n)]
    if with_cloud:
        # each refitted to its own pass's contour: one stem listed twice
        assert np.hypot(*(inv0.xy_m[a] - inv0.xy_m[b])) < 0.02
    else:
        np.testing.assert_allclose(inv0.xy_m[[a, b]], lm[[a, b]])


def test_merging_removes_the_tied_pair_from_the_quality_figures(world: World) -> None:
    tied, a, b = _tied(world)
    fe, sol = with_poses(tied, tied.truth_poses, "truth")
    cloud = project_scans(tied.flight, fe, tied.truth_poses, trajectory="truth")
    kept = map_quality(cloud, tree_inventory(tied.graph, sol, cloud, config=CFG), config=CFG)
    freed = map_quality(cloud, tree_inventory(tied.graph, replace(sol, loop_weight=np.zeros(1)), cloud, config=CFG), config=CFG)
    assert kept["trees"] == freed["trees"] - 1
    # on the true trajectory the two laps' circles coincide: one coincident pair fewer
    assert kept["coincident_landmarks"] + kept["duplicate_stems"] == freed["coincident_landmarks"] + freed["duplicate_stems"] - 1
