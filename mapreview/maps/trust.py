"""Never silently worse than the front-end: the rule on the truth-free map figures.

A global (or reviewed) solution is only worth its map if that map is at least as consistent as
the front-end's. The rule compares the figures of :func:`mapreview.maps.metrics.map_quality`
(lower is better for all) of a candidate map with those of the front-end map of the same flight:

* each figure is *worse* when it exceeds the front-end's by more than its tolerance
  (:data:`TOLERANCES`), *better* when it is below by more than it, else the same;
* the candidate map is **worse than the front-end** when at least :data:`MIN_WORSE` figures are
  worse and more figures are worse than better.

The two sharpness figures (point entropy, grid cells hit) see a map drawn twice at once; the
contour spread, duplicate stems and revisit distance see it on stems and revisits when there
are some. A figure that either map lacks (NaN, e.g. no revisit in a short log) does not vote.

:func:`assess` gives the verdict with the figures side by side; :func:`evidence` names what
pulls the solution most (landmarks by the chi-square of their observations, loops by their
residual, the largest odometry residuals), for the warning the pipeline, ``report.json`` and
the app show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, SupportsFloat, SupportsIndex

import numpy as np

from mapreview.types import PoseGraph, Solution

#: figure → (relative tolerance, absolute tolerance); a change within either is "the same"
TOLERANCES: dict[str, tuple[float, float]] = {
    "contour_spread_m": (0.10, 0.005),
    "duplicate_stems": (0.10, 2.0),
    "revisit_nn_m": (0.10, 0.005),
    "point_entropy_bits": (0.0, 0.10),
    "hit_cells": (0.10, 20.0),
}
#: at least this many figures worse (and more worse than better) make the map worse
MIN_WORSE = 2

LABELS = {
    "contour_spread_m": ("contour spread", "m"),
    "duplicate_stems": ("duplicate stems", ""),
    "revisit_nn_m": ("revisit NN distance", "m"),
    "point_entropy_bits": ("point entropy", "bits"),
    "hit_cells": ("grid cells hit", ""),
}


@dataclass(frozen=True)
class TrustVerdict:
    """The rule's answer for one candidate map against the front-end map.

    ``figures`` maps each figure to ``{"frontend", "candidate", "verdict"}`` with verdict
    "worse", "better", "same" or "n/a"; ``worse`` the map's verdict."""

    trajectory: str
    worse: bool
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def n_worse(self) -> int:
        return sum(f["verdict"] == "worse" for f in self.figures.values())

    @property
    def n_better(self) -> int:
        return sum(f["verdict"] == "better" for f in self.figures.values())

    def describe(self) -> str:
        """The worse figures in one phrase, e.g. ``point entropy 9.44 → 10.82 bits, …``."""
        parts = []
        for name, f in self.figures.items():
            if f["verdict"] != "worse":
                continue
            label, unit = LABELS.get(name, (name, ""))
            a, b = f["frontend"], f["candidate"]
            fmt = "{:.0f}" if name in ("duplicate_stems", "hit_cells") else "{:.3g}"
            parts.append(f"{label} {fmt.format(a)} → {fmt.format(b)}{(' ' + unit) if unit else ''}")
        return ", ".join(parts)


def _finite(v: object) -> float | None:
    if not isinstance(v, (SupportsFloat, SupportsIndex, str, bytes, bytearray, memoryview)):
        return None  # float() refuses it
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def compare_figure(name: str, frontend: object, candidate: object) -> str:
    """"worse", "better", "same" or "n/a" for one figure (lower is better)."""
    a, b = _finite(frontend), _finite(candidate)
    if a is None or b is None:
        return "n/a"
    rel, absolute = TOLERANCES[name]
    tol = max(rel * abs(a), absolute)
    if b > a + tol:
        return "worse"
    if b < a - tol:
        return "better"
    return "same"


def assess(frontend_quality: dict[str, Any], candidate_quality: dict[str, Any], *, trajectory: str = "global") -> TrustVerdict:
    """Apply the rule of the module docstring to two ``map_quality`` dicts."""
    figures = {}
    for name in TOLERANCES:
        a, b = frontend_quality.get(name), candidate_quality.get(name)
        figures[name] = {
            "frontend": _finite(a),
            "candidate": _finite(b),
            "verdict": compare_figure(name, a, b),
        }
    n_worse = sum(f["verdict"] == "worse" for f in figures.values())
    n_better = sum(f["verdict"] == "better" for f in figures.values())
    return TrustVerdict(trajectory=trajectory, worse=n_worse >= MIN_WORSE and n_worse > n_better, figures=figures)


def pull_candidates(solution: Solution, limit: int = 30) -> list[int]:
    """The landmarks in the solve whose pull is worth measuring: all of them up to ``limit``,
    else the ``limit`` with the largest chi-square."""
    cost = np.asarray(solution.landmark_cost, dtype=float)
    order = [int(i) for i in np.argsort(np.where(np.isfinite(cost), -cost, np.inf)) if np.isfinite(cost[i])]
    return order[:limit]


def evidence(graph: PoseGraph, solution: Solution, *, pull: dict[int, float] | None = None, top: int = 5) -> dict[str, Any]:
    """What pulls ``solution`` most: the landmarks in the solve that move the trajectory most
    when left out alone (``pull``: landmark → RMS pose shift in m, from
    ``GlobalSolver.landmark_pull``), else those with the largest chi-square of their
    observations (``Solution.landmark_cost``); the loops in the solve with the largest
    residuals, and the largest odometry residuals (whitened, with the keyframe stamps)."""
    t0 = int(graph.stamp_ns[0]) if graph.n_poses else 0
    out: dict[str, Any] = {"landmarks": [], "loops": [], "odometry": []}
    cost = np.asarray(solution.landmark_cost, dtype=float)
    pull = pull or {}
    if cost.size == len(graph.landmark_xy) and cost.size:
        n_obs = np.bincount(np.asarray(graph.obs_landmark, dtype=np.int64), minlength=cost.size)
        order = pull_candidates(solution, limit=cost.size)
        if pull:
            order = sorted(pull, key=lambda i: -pull[i]) + [i for i in order if i not in pull]
        for i in order[:top]:
            out["landmarks"].append(
                {
                    "id": int(i),
                    "pull_m": float(pull[i]) if i in pull else None,
                    "chi2": float(cost[i]),
                    "chi2_per_obs": float(cost[i] / max(n_obs[i], 1)),
                    "observations": int(n_obs[i]),
                    "xy": [float(v) for v in solution.landmark_xy[i]],
                }
            )
    if len(graph.loops) and len(solution.loop_residual) == len(graph.loops):
        used = [c for c in range(len(graph.loops)) if solution.loop_weight[c] > 0.5]
        used.sort(key=lambda c: -float(solution.loop_residual[c]))
        for c in used[:top]:
            lp = graph.loops[c]
            out["loops"].append(
                {
                    "id": int(lp.id),
                    "residual": float(solution.loop_residual[c]),
                    "from_t": (lp.stamp_i_ns - t0) * 1e-9,
                    "to_t": (lp.stamp_j_ns - t0) * 1e-9,
                }
            )
    odom = np.asarray(solution.odom_residual, dtype=float)
    if odom.size:
        for e in np.argsort(-np.nan_to_num(odom, nan=-np.inf))[:top]:
            k = int(graph.odom_to[e])
            out["odometry"].append(
                {"to_keyframe": k, "t": (int(graph.stamp_ns[k]) - t0) * 1e-9, "residual": float(odom[e])}
            )
    return out


def warning_record(
    verdict: TrustVerdict, graph: PoseGraph, solution: Solution, *, action: str, pull: dict[int, float] | None = None
) -> dict[str, Any]:
    """The ``report.json`` ``warnings`` entry of a map worse than the front-end's."""
    ev = evidence(graph, solution, pull=pull)
    lms = ", ".join(str(e["id"]) for e in ev["landmarks"][:3])
    message = f"the {verdict.trajectory} map is worse than the front-end's ({verdict.describe()})"
    if lms:
        message += f"; landmarks pulling most: {lms}"
    return {
        "kind": "worse_than_frontend",
        "trajectory": verdict.trajectory,
        "message": message,
        "action": action,
        "figures": verdict.figures,
        "evidence": ev,
    }
