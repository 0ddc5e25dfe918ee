"""Pairwise consistency maximization (PCM, Mangelson et al. 2018) for loop candidates.

Two loops ``u = (i_u, j_u)`` and ``v = (i_v, j_v)`` are consistent when the cycle
``z_u ⊕ (x_ju⁻¹ x_jv) ⊕ z_v⁻¹ ⊕ (x_iv⁻¹ x_iu)`` — loop u, the reference trajectory from j_u to
j_v, loop v backwards, the trajectory back to i_u — is the identity within a chi-square bound.
The covariance of the cycle is approximated by the two loops' plus the odometry accumulated
along both trajectory segments (each step's covariance summed, frames ignored: a conservative
first-order bound for small yaw drift). The kept set is a large clique of the consistency graph
(greedy, highest degree first) — pure numpy, no optimizer.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from mapreview.config import BackendConfig
from mapreview.geometry import compose, inverse, relative, wrap_angle
from mapreview.types import PoseGraph


def pcm_consistent_set(
    graph: PoseGraph, candidates: list[int], reference: np.ndarray, config: BackendConfig
) -> set[int]:
    """The indices (into ``graph.loops``) of ``candidates`` that form the largest mutually
    consistent set found; ``reference`` ``(K, 3)`` is the trajectory without those loops."""
    if len(candidates) <= 1:
        # a single loop cannot be checked against another; keep it unless it contradicts the
        # reference alone
        return {c for c in candidates if _self_consistent(graph, c, reference, config)}
    thr = float(chi2.ppf(config.pcm_probability, 3))
    # cumulative odometry covariance along the chain (diagonal bound)
    odom_var = np.zeros((graph.n_poses, 3))
    order = np.argsort(graph.odom_to)
    for e in order:
        odom_var[graph.odom_to[e]] = np.diag(graph.odom_cov[e])
    cum = np.cumsum(odom_var, axis=0)
    loops = [graph.loops[c] for c in candidates]
    n = len(loops)
    ok = np.zeros((n, n), dtype=bool)
    for a in range(n):
        u = loops[a]
        for b in range(a + 1, n):
            v = loops[b]
            cyc = compose(
                compose(
                    compose(u.rel_pose, relative(reference[u.j], reference[v.j])),
                    inverse(v.rel_pose),
                ),
                relative(reference[v.i], reference[u.i]),
            )
            var = np.diag(u.cov) + np.diag(v.cov)
            var = (
                var
                + np.abs(cum[max(u.j, v.j)] - cum[min(u.j, v.j)])
                + np.abs(cum[max(u.i, v.i)] - cum[min(u.i, v.i)])
            )
            e = np.array([cyc[0], cyc[1], wrap_angle(cyc[2])])
            ok[a, b] = ok[b, a] = float(np.sum(e * e / var)) <= thr
    # greedy clique: by degree, add a loop if it agrees with every loop already in
    clique: list[int] = []
    for a in np.argsort(-ok.sum(1), kind="stable"):
        if all(ok[a, b] for b in clique):
            clique.append(int(a))
    if len(clique) == 1 and ok.sum() == 0:
        # nothing agrees with anything: keep only the loops the reference itself supports
        return {c for c in candidates if _self_consistent(graph, c, reference, config)}
    return {candidates[a] for a in clique}


def _self_consistent(
    graph: PoseGraph, c: int, reference: np.ndarray, config: BackendConfig
) -> bool:
    lp = graph.loops[c]
    d = relative(reference[lp.i], reference[lp.j])
    e = np.asarray(lp.rel_pose) - d
    e[2] = wrap_angle(e[2])
    # without a second loop the only test is against the reference's drift: loose bound
    step_var = np.diag(graph.odom_cov.mean(axis=0)) if len(graph.odom_cov) else np.zeros(3)
    var = np.diag(lp.cov) + step_var * (lp.j - lp.i)
    return float(np.sum(e * e / var)) <= float(chi2.ppf(config.pcm_probability, 3))
