"""Pairwise consistency maximization (PCM, Mangelson et al. 2018) for loop candidates.

Two loops ``u = (i_u, j_u)`` and ``v = (i_v, j_v)`` are consistent when the cycle
``z_u ⊕ (x_ju⁻¹ x_jv) ⊕ z_v⁻¹ ⊕ (x_iv⁻¹ x_iu)`` — loop u, the reference trajectory from j_u to
j_v, loop v backwards, the trajectory back to i_u — is the identity within a chi-square bound.
The covariance of the cycle is approximated by the two loops' plus the odometry accumulated
along both trajectory segments (each step's covariance summed, frames ignored) plus the
segments' accumulated heading variance times their squared length (the lever arm) on x and y. The kept set is a large clique of the consistency graph
(greedy, highest degree first) — pure numpy, no optimizer.
"""

from __future__ import annotations

import numpy as np

from mapreview.backend import chi2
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
    z = np.array([lp.rel_pose for lp in loops], dtype=float)
    zi = np.array([lp.i for lp in loops])
    zj = np.array([lp.j for lp in loops])
    var_loop = np.array([np.diag(lp.cov) for lp in loops], dtype=float)
    z_inv = inverse(z)
    ok = np.zeros((n, n), dtype=bool)
    # all pairs, vectorized in blocks of rows so that memory stays bounded (O(n^2) tests)
    rows = max(1, 2_000_000 // max(n, 1))
    for a0 in range(0, n, rows):
        a = np.arange(a0, min(n, a0 + rows))
        along_j = relative(reference[zj[a]][:, None], reference[zj][None])
        back_i = relative(reference[zi][None], reference[zi[a]][:, None])
        cyc = compose(compose(compose(z[a][:, None], along_j), z_inv[None]), back_i)
        seg_j = np.abs(cum[zj[a]][:, None] - cum[zj][None])
        seg_i = np.abs(cum[zi[a]][:, None] - cum[zi][None])
        var = var_loop[a][:, None] + var_loop[None] + seg_j + seg_i
        # heading uncertainty along a segment moves its far end by the lever arm
        lever_j = np.sum((reference[zj[a]][:, None, :2] - reference[zj][None, :, :2]) ** 2, -1)
        lever_i = np.sum((reference[zi[a]][:, None, :2] - reference[zi][None, :, :2]) ** 2, -1)
        var[..., :2] += (seg_j[..., 2] * lever_j + seg_i[..., 2] * lever_i)[..., None]
        cyc[..., 2] = wrap_angle(cyc[..., 2])
        ok[a] = np.sum(cyc * cyc / var, axis=-1) <= thr
    np.fill_diagonal(ok, False)
    # greedy clique: by degree, add a loop if it agrees with every loop already in
    clique: list[int] = []
    compatible = np.ones(n, dtype=bool)
    for a in np.argsort(-ok.sum(1), kind="stable"):
        if compatible[a]:
            clique.append(int(a))
            compatible &= ok[a]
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
