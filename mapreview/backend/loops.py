"""Loop-closure candidates: spatial search over the current estimate, then verification by
feature-based scan matching (paper §IV-C), each candidate keeping its evidence.

Search: a KD-tree (SciPy) over the keyframe positions finds, for a query keyframe ``j``, the
earlier keyframes ``i`` within ``loop_search_radius_m`` that are at least
``loop_min_separation_s`` older — not all pairs. Verification: RANSAC over pairs of trees (two
trees of ``j`` and two of ``i`` at the same mutual distance give a rigid hypothesis, gated by the
front-end's yaw), scored by the trees that agree within ``loop_inlier_gate_m``; the winner is
refit in closed form (:func:`mapreview.frontend.matching.rigid_transform_2d`) on its inliers.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from mapreview.config import BackendConfig
from mapreview.frontend.matching import MatchResult, rigid_transform_2d
from mapreview.geometry import relative, rot2, wrap_angle
from mapreview.lazy import lazy_module
from mapreview.types import FrontEnd, LoopCandidate, TreeFeatures

if TYPE_CHECKING:
    from scipy import spatial
else:
    spatial = lazy_module("scipy.spatial")

log = logging.getLogger(__name__)

# Trees closer than this within one scan give a poorly conditioned rotation hypothesis.
MIN_PAIR_SPAN_M = 1.0
# Radii of the same tree seen twice differ by less than this (plus 30 % of the radius).
RADIUS_TOL_M = 0.1


def detect_loops(frontend: FrontEnd, config: BackendConfig) -> tuple[LoopCandidate, ...]:
    """Verified loop candidates ``i < j`` of one flight, in order of ``j``.

    A query keyframe is tried against at most ``loop_max_tries`` earlier passes (the nearest
    keyframe of each pass); after a verified candidate the next query waits ``loop_every_s``.
    """
    k = len(frontend)
    if k < 2:
        return ()
    poses = np.asarray(frontend.poses, float)
    stamps = np.asarray(frontend.stamp_ns, dtype=np.int64)
    n_feat = np.array([len(f) for f in frontend.features])
    min_sep = int(config.loop_min_separation_s * 1e9)
    every = int(config.loop_every_s * 1e9)
    usable = np.flatnonzero(n_feat >= config.loop_min_inliers)
    if len(usable) < 2:
        return ()
    tree = spatial.cKDTree(poses[usable, :2])
    rng = np.random.default_rng(config.loop_seed)
    loops: list[LoopCandidate] = []
    last_found = None
    n_verified = 0
    for j in usable:
        if last_found is not None and stamps[j] - last_found < every:
            continue
        near = usable[tree.query_ball_point(poses[j, :2], config.loop_search_radius_m)]
        near = near[stamps[j] - stamps[near] >= min_sep]
        if len(near) == 0:
            continue
        dist = np.linalg.norm(poses[near, :2] - poses[j, :2], axis=1)
        for i in _one_per_pass(near[np.argsort(dist)], stamps, min_sep, config.loop_max_tries):
            prior = relative(poses[i], poses[j])
            n_verified += 1
            m = verify_loop(frontend.features[i], frontend.features[j], prior, config, rng)
            if not m.ok:
                continue
            loops.append(
                LoopCandidate(
                    id=len(loops),
                    i=int(i),
                    j=int(j),
                    stamp_i_ns=int(stamps[i]),
                    stamp_j_ns=int(stamps[j]),
                    rel_pose=m.rel_pose,
                    cov=m.cov,
                    matches=m.matches,
                    inliers=m.inliers,
                    rmse_m=m.rmse_m,
                    odom_disagreement=odom_disagreement(m.rel_pose, prior),
                )
            )
            last_found = stamps[j]
            break
    log.info("loops: %d verified of %d tried", len(loops), n_verified)
    return tuple(loops)


def odom_disagreement(rel_pose: np.ndarray, odom_rel: np.ndarray) -> np.ndarray:
    """``(3,)`` ``rel_pose - odom_rel`` with the yaw difference wrapped."""
    d = np.asarray(rel_pose, float) - np.asarray(odom_rel, float)
    d[2] = float(wrap_angle(d[2]))
    return d


def _one_per_pass(order: np.ndarray, stamps: np.ndarray, min_sep: int, n: int) -> list[int]:
    """The first ``n`` keyframes of ``order`` that are ``min_sep`` apart in time, so that the
    tries go to different passes over the place instead of neighbours on one pass."""
    chosen: list[int] = []
    for i in order:
        if all(abs(int(stamps[i]) - int(stamps[c])) >= min_sep for c in chosen):
            chosen.append(int(i))
            if len(chosen) >= n:
                break
    return chosen


def verify_loop(
    feats_i: TreeFeatures,
    feats_j: TreeFeatures,
    prior_rel: np.ndarray,
    config: BackendConfig,
    rng: np.random.Generator | None = None,
) -> MatchResult:
    """Match the trees of keyframe ``j`` against those of ``i``.

    ``prior_rel`` ``(3,)`` is the front-end's pose of ``j`` in ``i``'s frame; only its yaw
    gates the hypotheses (its translation may have drifted by metres). The result's
    ``rel_pose`` is the pose of ``j`` in ``i``'s frame, ``matches`` ``(P, 2)`` pairs
    ``(feature of i, feature of j)``, ``cov`` ``(3, 3)`` in GTSAM's Pose2 tangent convention
    (translation in ``j``'s frame, then yaw).
    """
    rng = rng or np.random.default_rng(0)
    a, b = np.asarray(feats_i.xy_m, float), np.asarray(feats_j.xy_m, float)
    fail = MatchResult(
        np.zeros(3), np.eye(3), np.zeros((0, 2), dtype=np.int64), 0, float("nan"), False
    )
    if len(a) < config.loop_min_inliers or len(b) < config.loop_min_inliers:
        return fail
    gate = float(config.loop_inlier_gate_m)
    hyp = _hypotheses(a, b, feats_i.radius_m, feats_j.radius_m, prior_rel, config, rng)
    if len(hyp) == 0:
        return fail
    tree_a = spatial.cKDTree(a)
    # score every hypothesis at once: transform j's trees, count those near one of i's trees
    moved = np.einsum("hij,nj->hni", rot2(hyp[:, 2]), b) + hyp[:, None, :2]
    d, _ = tree_a.query(moved.reshape(-1, 2), distance_upper_bound=gate)
    score = np.isfinite(d).reshape(len(hyp), len(b)).sum(1)
    best = hyp[int(np.argmax(score))]
    # refit in closed form on the inliers, twice (the association may grow)
    pairs = np.zeros((0, 2), dtype=np.int64)
    for _ in range(2):
        pairs = _mutual_pairs(tree_a, b, best, gate)
        if len(pairs) < 2:
            return fail
        best = rigid_transform_2d(b[pairs[:, 1]], a[pairs[:, 0]])
    pairs = _mutual_pairs(tree_a, b, best, gate)
    if len(pairs) < 2:
        return fail
    res = a[pairs[:, 0]] - (b[pairs[:, 1]] @ rot2(best[2]).T + best[:2])
    rmse = float(np.sqrt(np.mean(np.sum(res * res, 1))))
    n_in = len(pairs)
    ratio = n_in / min(len(a), len(b))
    ok = (
        n_in >= config.loop_min_inliers
        and ratio >= config.loop_min_inlier_ratio
        and rmse <= config.loop_max_rmse_m
    )
    cov = _alignment_covariance(b[pairs[:, 1]], best, feats_i, feats_j, pairs, rmse)
    return MatchResult(best, cov, pairs, n_in, rmse, bool(ok))


def _hypotheses(
    a: np.ndarray,
    b: np.ndarray,
    ra: np.ndarray,
    rb: np.ndarray,
    prior_rel: np.ndarray,
    config: BackendConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """``(H, 3)`` rigid hypotheses (pose of j in i) from pairs of trees of equal span."""
    gate = float(config.loop_inlier_gate_m)
    da = np.linalg.norm(a[:, None] - a[None], axis=2)
    ia, ja = np.nonzero(np.triu(da > MIN_PAIR_SPAN_M, 1))
    if len(ia) == 0:
        return np.zeros((0, 3))
    # both orders of each of i's pairs: (a1, a2) and (a2, a1)
    ia, ja = np.concatenate([ia, ja]), np.concatenate([ja, ia])
    span_a = da[ia, ja]
    order = np.argsort(span_a)
    ia, ja, span_a = ia[order], ja[order], span_a[order]
    db = np.linalg.norm(b[:, None] - b[None], axis=2)
    ib, jb = np.nonzero(np.triu(db > MIN_PAIR_SPAN_M, 1))
    if len(ib) == 0:
        return np.zeros((0, 3))
    take = rng.permutation(len(ib))[: config.loop_ransac_iters]
    out = []
    yaw_gate = np.radians(config.loop_yaw_gate_deg)
    rad_tol_a = RADIUS_TOL_M + 0.3 * ra
    for p in take:
        b1, b2 = ib[p], jb[p]
        s = db[b1, b2]
        lo, hi = np.searchsorted(span_a, [s - 2 * gate, s + 2 * gate])
        if hi <= lo:
            continue
        a1, a2 = ia[lo:hi], ja[lo:hi]
        same = (np.abs(ra[a1] - rb[b1]) <= rad_tol_a[a1]) & (
            np.abs(ra[a2] - rb[b2]) <= rad_tol_a[a2]
        )
        a1, a2 = a1[same], a2[same]
        if len(a1) == 0:
            continue
        va, vb = a[a2] - a[a1], b[b2] - b[b1]
        yaw = np.arctan2(va[:, 1], va[:, 0]) - np.arctan2(vb[1], vb[0])
        yaw = wrap_angle(yaw)
        keep = np.abs(wrap_angle(yaw - prior_rel[2])) <= yaw_gate
        if not keep.any():
            continue
        yaw, a1 = yaw[keep], a1[keep]
        t = a[a1] - np.einsum("hij,j->hi", rot2(yaw), b[b1])
        out.append(np.column_stack([t, yaw]))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _mutual_pairs(tree_a: spatial.cKDTree, b: np.ndarray, pose: np.ndarray, gate: float) -> np.ndarray:
    """``(P, 2)`` pairs ``(i-feature, j-feature)`` that are mutual nearest neighbours within
    ``gate`` once j's trees are moved by ``pose``."""
    moved = b @ rot2(pose[2]).T + pose[:2]
    # scipy-stubs type the query's result as scalar-or-array; a (P, 2) query gives arrays
    d_q, ia_q = tree_a.query(moved, distance_upper_bound=gate)
    d, ia = np.asarray(d_q), np.asarray(ia_q)
    ok = np.isfinite(d)
    if not ok.any():
        return np.zeros((0, 2), dtype=np.int64)
    jb = np.flatnonzero(ok)
    ia = ia[ok]
    d = d[ok]
    # keep, for each tree of i, only its closest tree of j
    best: dict[int, tuple[float, int]] = {}
    for ai, bj, dist in zip(ia.tolist(), jb.tolist(), d.tolist(), strict=True):
        if ai not in best or dist < best[ai][0]:
            best[ai] = (dist, bj)
    return np.array(sorted((ai, bj) for ai, (_, bj) in best.items()), dtype=np.int64)


def _alignment_covariance(
    b_in: np.ndarray,
    pose: np.ndarray,
    feats_i: TreeFeatures,
    feats_j: TreeFeatures,
    pairs: np.ndarray,
    rmse: float,
) -> np.ndarray:
    """Covariance of the closed-form alignment, in GTSAM's Pose2 tangent convention.

    The least-squares information is ``sum J^T J / sigma^2`` with ``J = [I, dR/dyaw b]`` for a
    perturbation of ``(t, yaw)``; sigma is the larger of the residual RMS and the features'
    own position std. GTSAM perturbs a Pose2 on the right, i.e. the translation in ``j``'s
    frame, so the translation block is rotated by ``R(yaw)^T``.
    """
    c, s = np.cos(pose[2]), np.sin(pose[2])
    jac = np.zeros((len(b_in), 2, 3))
    jac[:, 0, 0] = jac[:, 1, 1] = 1.0
    jac[:, 0, 2] = -s * b_in[:, 0] - c * b_in[:, 1]
    jac[:, 1, 2] = c * b_in[:, 0] - s * b_in[:, 1]
    var_feat = 0.5 * (
        np.trace(feats_i.cov_xy[pairs[:, 0]], axis1=1, axis2=2).mean()
        + np.trace(feats_j.cov_xy[pairs[:, 1]], axis1=1, axis2=2).mean()
    )
    sigma2 = max(0.5 * rmse**2, float(var_feat) if np.isfinite(var_feat) else 0.0, 1e-6)
    info = np.einsum("nki,nkj->ij", jac, jac) / sigma2
    cov_t = np.linalg.pinv(info)
    rot = np.eye(3)
    rot[:2, :2] = rot2(pose[2]).T
    cov = rot @ cov_t @ rot.T
    return 0.5 * (cov + cov.T)
