"""Never silently worse than the front-end: on the real logs the global solution is at least as
good as the front-end against their motion-capture truth; the rule on the truth-free figures
fires on a map dragged by false landmarks (with the evidence naming them) and falls back; it
stays quiet on good maps (the sample logs: tests/test_pipeline_process.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mapreview.backend.landmarks import MOVING
from mapreview.backend.solver import GlobalSolver, frontend_solution
from mapreview.config import Config
from mapreview.geometry import inverse, transform_points
from mapreview.maps.trust import assess, compare_figure
from mapreview.pipeline import process, run, trusted_global


def _ate(report: dict, kind: str) -> float:
    return report["truth"][kind]["trajectory"]["ate_rmse_m"]


@pytest.mark.parametrize("name", ["datmo_parallel.bag", "datmo_intersection.bag"])
def test_global_is_not_worse_than_the_frontend_on_real_logs(real_data, tmp_path, name):
    result = process(real_data / name, Config(), out_dir=tmp_path / "out", use_cache=False)
    r = result.report
    fe, gl = _ate(r, "frontend"), _ate(r, "global")
    c = r["counts"]
    print(
        f"{name}: front-end ATE {fe:.3f} m, global ATE {gl:.3f} m; landmarks {c['landmarks']}, "
        f"kept {c['landmarks_kept']}, rejected {c['landmarks_rejected']}, fallback {r['trust']['fallback']}"
    )
    assert gl <= fe + 1e-9
    assert c["landmarks_kept"] + sum(c["landmarks_rejected"].values()) == c["landmarks"]
    # the moving car and the people are seen as moving
    assert c["landmarks_rejected"].get(MOVING, 0) >= 1


def test_forced_bad_landmarks_fire_the_warning_and_fall_back(real_data, tmp_path):
    """Without the landmark tests the datmo_parallel trajectory is dragged by the moving car
    (global ATE about 2 m against 0.25 m): the rule sees it, names the landmarks, and the
    pipeline falls back to the solution without landmarks."""
    log = real_data / "datmo_parallel.bag"
    off = Config().with_overrides("backend", landmark_gating=False)
    result = process(log, off, out_dir=tmp_path / "fallback", use_cache=False)
    r = result.report
    assert r["trust"]["fallback"] == "landmarks"
    (w,) = r["warnings"]
    assert w["kind"] == "worse_than_frontend" and "fell back" in w["action"]
    worse = [k for k, f in w["figures"].items() if f["verdict"] == "worse"]
    assert len(worse) >= 2 and "point_entropy_bits" in worse
    ev = w["evidence"]["landmarks"]
    assert len(ev) >= 3 and ev[0]["pull_m"] >= ev[-1]["pull_m"] >= 0 and ev[0]["pull_m"] > 0.1
    assert "WARNING: the global map is worse than the front-end's" in result.summary()
    assert _ate(r, "global") == pytest.approx(_ate(r, "frontend"), abs=1e-6)
    assert r["counts"]["landmarks_kept"] == 0 and r["counts"]["landmarks_rejected"] == {"fallback": 13}

    # without the fall-back the warning still says it, and the bad solution is kept
    keep = off.with_overrides("backend", trust_fallback=False)
    kept = process(log, keep, out_dir=tmp_path / "kept", use_cache=False)
    (w2,) = kept.report["warnings"]
    assert "kept it" in w2["action"]
    print(f"datmo_parallel without landmark tests: front-end ATE {_ate(r, 'frontend'):.3f} m, "
          f"global {_ate(kept.report, 'global'):.3f} m, after the fall-back {_ate(r, 'global'):.3f} m")
    assert _ate(kept.report, "global") > 2 * _ate(kept.report, "frontend")


def _planted(graph, flight, *, speed_mps: float = 0.8):
    """``graph`` with one more landmark: a point going alongside the vehicle (1 m to its left,
    drifting forward at ``speed_mps``), observed from every keyframe — a false tree."""
    from mapreview.maps.metrics import truth_at

    truth = truth_at(flight, graph.stamp_ns)
    t = (graph.stamp_ns - graph.stamp_ns[0]) * 1e-9
    heading = truth[0, 2]
    world = truth[:, :2] + np.array([-np.sin(heading), np.cos(heading)]) * 1.0
    world = world + np.outer(t, [np.cos(heading), np.sin(heading)]) * speed_mps
    body = np.array([transform_points(inverse(p), w[None])[0] for p, w in zip(truth, world, strict=True)])
    new = len(graph.landmark_xy)
    k = np.arange(graph.n_poses)
    return dataclasses.replace(
        graph,
        landmark_xy=np.vstack([graph.landmark_xy, world.mean(0)]),
        landmark_radius_m=np.append(graph.landmark_radius_m, 0.2),
        obs_pose=np.concatenate([graph.obs_pose, k]),
        obs_landmark=np.concatenate([graph.obs_landmark, np.full(len(k), new)]),
        obs_xy=np.vstack([graph.obs_xy, body]),
        obs_cov=np.concatenate([graph.obs_cov, np.tile(np.eye(2) * 0.01**2, (len(k), 1, 1))]),
    ), new


def test_a_planted_false_landmark_is_named_by_the_evidence(real_data, tmp_path):
    base = run(real_data / "datmo_intersection.bag", Config(), use_cache=False)
    graph, planted = _planted(base.graph, base.flight)
    fe = frontend_solution(graph)
    off = Config().with_overrides("backend", landmark_gating=False, trust_fallback=False)
    sol, trust = trusted_global(base.flight, base.frontend, graph, GlobalSolver(graph, off.backend), off, fe)
    (w,) = trust["warnings"]
    assert w["evidence"]["landmarks"][0]["id"] == planted
    assert f"landmarks pulling most: {planted}" in w["message"]
    # with the landmark tests it is rejected as moving and the map is not worse
    on = Config()
    sol, trust = trusted_global(base.flight, base.frontend, graph, GlobalSolver(graph, on.backend), on, fe)
    assert sol.landmark_reason[planted] == MOVING and sol.landmark_status[planted] == "rejected"
    assert trust["warnings"] == []


def test_the_rule_on_figures():
    fe = {"contour_spread_m": 0.14, "duplicate_stems": 9, "revisit_nn_m": 0.065, "point_entropy_bits": 9.44, "hit_cells": 1517}
    bad = {"contour_spread_m": 0.15, "duplicate_stems": 6, "revisit_nn_m": 0.084, "point_entropy_bits": 10.8, "hit_cells": 4309}
    v = assess(fe, bad)
    assert v.worse and v.n_worse == 3 and v.n_better == 1
    assert "point entropy 9.44 → 10.8 bits" in v.describe()
    assert not assess(fe, fe).worse
    good = {k: x * 0.8 for k, x in fe.items()}
    assert not assess(fe, good).worse and assess(fe, good).n_better >= 4
    # one worse figure is not enough; a missing figure does not vote
    one = dict(fe, hit_cells=3000)
    assert not assess(fe, one).worse
    assert compare_figure("revisit_nn_m", None, 0.1) == "n/a"
    assert compare_figure("revisit_nn_m", float("nan"), 0.1) == "n/a"
    assert not assess(dict(fe, revisit_nn_m=None), dict(fe, revisit_nn_m=9.0, hit_cells=3000)).worse


def _people_landmarks(result, sim) -> np.ndarray:
    """``(L,)`` landmarks on a walking person: their observations, on the global poses aligned
    to the truth, lie within 0.35 m of a person's centre at the time (median)."""
    from mapreview.geometry import align_se2, rot2
    from mapreview.maps.metrics import truth_at

    g, sol = result.graph, result.solutions["global"]
    align = align_se2(sol.poses, truth_at(result.flight, g.stamp_ns))
    p = sol.poses[g.obs_pose]
    world = transform_points(align, np.einsum("nij,nj->ni", rot2(p[:, 2]), g.obs_xy) + p[:, :2])
    t = (g.stamp_ns[g.obs_pose] - g.stamp_ns[0]) * 1e-9
    d = np.array([np.min(np.hypot(*(sim.world.movers.at(ti) - w).T)) for ti, w in zip(t, world, strict=True)])
    return np.array([np.median(d[g.obs_landmark == i]) < 0.35 for i in range(len(g.landmark_xy))])


def test_people_walking_in_the_forest_are_rejected_and_do_not_hurt(tmp_path):
    """The simulator's walking people (``sim.moving_objects``) look like stems to the
    detector: their landmarks are left out as moving, and the global trajectory is as good as
    in the same forest without them (within 20 %)."""
    from mapreview.config import SimConfig
    from mapreview.sim import simulate

    ate = {}
    for n in (0, 4):
        sim = simulate(SimConfig(seed=3, duration_s=40.0, moving_objects=n), tmp_path / f"people{n}.mcap")
        result = run(sim.path, Config(), use_cache=False)
        r = result.report  # what report.json holds
        ate[n] = _ate(r, "global")
        assert r["warnings"] == []
        if n:
            people = _people_landmarks(result, sim)
            status = result.solutions["global"].landmark_status
            rejected = int((status[people] == "rejected").sum())
            print(
                f"forest with {n} people: {people.sum()} landmarks on people, {rejected} rejected; "
                f"report counts {r['counts']['landmarks_rejected']}; global ATE {ate[n]:.4f} m "
                f"(without people {ate[0]:.4f} m), front-end ATE {_ate(r, 'frontend'):.4f} m"
            )
            assert people.sum() >= 5
            assert rejected >= 0.9 * people.sum()
            assert r["counts"]["landmarks_rejected"].get(MOVING, 0) >= 0.8 * people.sum()
            # the static stems stay (the rest left out are mostly branch clusters and bushes
            # whose outline changes with the view)
            assert np.mean(status[~people] == "kept") >= 0.8
    assert ate[4] <= 1.2 * ate[0]
