"""Loop closures verified by scan matching, for keyframes without enough trees (rooms,
corridors, the classic indoor robot logs), where :func:`mapreview.backend.loops.detect_loops`
has no features to match.

Proposals: the keyframe positions of the current estimate in a KD-tree (SciPy), as for the
tree loops, but the search radius around a query keyframe ``j`` grows with the drift the
odometry may have accumulated since an earlier keyframe ``i``: ``max(loop_search_radius_m,
3 sigma)`` (up to ``scan_loop_max_radius_m``), sigma from the odometry covariances summed
along the chain (translation variances plus each step's yaw variance times the squared
distance to ``j``). A query keyframe is tried at most once per ``loop_every_s`` and per
``scan_loop_every_m`` of path, against the nearest keyframe of at most ``loop_max_tries``
earlier passes, until ``scan_loop_passes`` of them verified.

Verification: the front-end's ICP with search (:func:`mapreview.frontend.icp.register_search`:
a correlative search over yaws and translations within the drift, Open3D ICP refining the
best guesses) of ``j``'s scan against a local submap of ``i`` and its neighbours placed on the
front-end poses. Accepted when the ICP overlaps enough (``scan_loop_min_overlap`` of ``j``'s
points have a submap point within the fine correspondence distance, and
``scan_loop_min_map_overlap`` of the submap's points within ``j``'s reach a point of ``j``),
fits well (``scan_loop_max_rmse_m``) and is not degenerate: along a
corridor the translation's information is nearly singular, the match aliased, so the ratio of
the translation variances must stay below ``scan_loop_max_degeneracy``. The robust classifier
of the solver decides about the rest.

The candidate's evidence: ``rel_pose``, ``cov`` (from the point-to-line information of the
ICP's correspondences, :func:`mapreview.frontend.submap.line_covariance`, in GTSAM's Pose2
tangent convention), ``inliers`` (point correspondences), ``rmse_m``; ``matches`` is empty (a
scan-verified loop matches no trees).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from mapreview.backend.loops import _one_per_pass, odom_disagreement
from mapreview.config import BackendConfig
from mapreview.errors import SolverError
from mapreview.frontend import icp, submap
from mapreview.geometry import compose, relative, wrap_angle
from mapreview.lazy import lazy_module
from mapreview.types import FrontEnd, LoopCandidate

if TYPE_CHECKING:
    from scipy import spatial
else:
    spatial = lazy_module("scipy.spatial")

log = logging.getLogger(__name__)


def scan_loops_wanted(frontend: FrontEnd, config: BackendConfig, min_trees: int) -> bool:
    """Whether scan-verified loops are searched (``backend.scan_loops``): ``auto`` does when
    most keyframes hold fewer than ``min_trees`` tree features (the front-end's
    ``min_trees_for_features``)."""
    if config.scan_loops != "auto":
        return config.scan_loops == "on"
    if len(frontend) == 0:
        return False
    n_feat = np.array([len(f) for f in frontend.features])
    return bool(np.mean(n_feat < min_trees) > 0.5)


def drift_sigma(frontend: FrontEnd, j: int) -> np.ndarray:
    """``(j,)`` std (m) of the position of keyframe ``j`` relative to each earlier keyframe
    ``i``, from the odometry covariances of the steps ``i .. j-1``: their translation variances
    plus their yaw variances times the squared distance from the step to ``j``."""
    poses = np.asarray(frontend.poses, float)
    cov = np.asarray(frontend.odom_cov, float)[:j]
    d2 = np.sum((poses[j, :2] - poses[:j, :2]) ** 2, axis=1)
    term = cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2] * d2
    term = np.where(np.isfinite(term), term, 0.0)
    return np.sqrt(np.cumsum(term[::-1])[::-1])


def detect_scan_loops(
    frontend: FrontEnd,
    scans: Sequence[np.ndarray],
    config: BackendConfig,
    *,
    skip: set[int] | frozenset[int] = frozenset(),
    first_id: int = 0,
) -> tuple[LoopCandidate, ...]:
    """Scan-verified loop candidates ``i < j``, in order of ``j``; ids from ``first_id``.

    ``scans``: one ``(N, 2)`` array of valid scan points per keyframe, in the body frame
    (e.g. :func:`mapreview.maps.project.scan_points_body`). Query keyframes in ``skip``
    (those that closed a loop by trees already) are not tried.
    """
    k = len(frontend)
    if len(scans) != k:
        raise SolverError(f"{len(scans)} scans for {k} keyframes: pass one scan per keyframe")
    if k < 2:
        return ()
    poses = np.asarray(frontend.poses, float)
    stamps = np.asarray(frontend.stamp_ns, dtype=np.int64)
    min_sep = int(config.loop_min_separation_s * 1e9)
    every = int(config.loop_every_s * 1e9)
    step = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))]
    tree = spatial.cKDTree(poses[:, :2])
    clouds: dict[int, icp.ScanCloud] = {}

    def cloud(i: int) -> icp.ScanCloud:
        if i not in clouds:
            clouds[i] = icp.make_cloud(np.asarray(scans[i], float), voxel_m=config.scan_loop_voxel_m)
        return clouds[i]

    loops: list[LoopCandidate] = []
    last_t, last_s = None, None
    n_tried = 0
    for j in range(k):
        if j in skip or len(scans[j]) < config.scan_loop_min_points:
            continue
        if last_t is not None and (stamps[j] - last_t < every or step[j] - last_s < config.scan_loop_every_m):
            continue
        found = _proposals(frontend, tree, j, min_sep, config)
        if found is None:
            continue
        near, sigma = found
        last_t, last_s = stamps[j], step[j]
        n_found = 0
        for i in _one_per_pass(near, stamps, min_sep, config.loop_max_tries):
            if len(scans[i]) < config.scan_loop_min_points:
                continue
            n_tried += 1
            cand = _verify(frontend, poses, cloud, i, j, float(sigma[i]), config)
            if cand is None:
                continue
            loops.append(_candidate(first_id + len(loops), frontend, i, j, cand))
            n_found += 1
            if n_found >= config.scan_loop_passes:
                break
    log.info("scan loops: %d verified of %d tried", len(loops), n_tried)
    return tuple(loops)


def _proposals(
    frontend: FrontEnd, tree: spatial.cKDTree, j: int, min_sep: int, config: BackendConfig
) -> tuple[np.ndarray, np.ndarray] | None:
    """The earlier keyframes within the drift's search radius of ``j`` (``tree``: a KD-tree of
    the keyframe positions), at least ``min_sep`` ns before it, nearest first, and the drift's
    std ``(j,)`` relative to each earlier keyframe; None when there are none."""
    poses = np.asarray(frontend.poses, float)
    stamps = np.asarray(frontend.stamp_ns, dtype=np.int64)
    older = np.flatnonzero(stamps[j] - stamps[:j] >= min_sep)
    if len(older) == 0:
        return None
    sigma = drift_sigma(frontend, j)
    radius = np.clip(3.0 * sigma, config.loop_search_radius_m, config.scan_loop_max_radius_m)
    near = np.asarray(tree.query_ball_point(poses[j, :2], float(radius[older].max())), dtype=np.int64)
    near = near[(near < j) & (stamps[j] - stamps[np.minimum(near, j)] >= min_sep)]
    dist = np.linalg.norm(poses[near, :2] - poses[j, :2], axis=1)
    near, dist = near[dist <= radius[near]], dist[dist <= radius[near]]
    if len(near) == 0:
        return None
    return near[np.argsort(dist)], sigma


def _candidate(
    loop_id: int, frontend: FrontEnd, i: int, j: int, verified: tuple[np.ndarray, np.ndarray, int, float]
) -> LoopCandidate:
    """The loop candidate of a verified match ``(rel_pose, cov, inliers, rmse)`` of ``j`` in
    ``i``'s frame, with its disagreement with the front-end's relative pose."""
    rel, cov, inliers, rmse = verified
    poses = np.asarray(frontend.poses, float)
    prior = relative(poses[i], poses[j])
    return LoopCandidate(
        id=loop_id,
        i=int(i),
        j=int(j),
        stamp_i_ns=int(frontend.stamp_ns[i]),
        stamp_j_ns=int(frontend.stamp_ns[j]),
        rel_pose=rel,
        cov=cov,
        matches=np.zeros((0, 2), dtype=np.int64),
        inliers=inliers,
        rmse_m=rmse,
        odom_disagreement=odom_disagreement(rel, prior),
    )


def _verify(
    frontend: FrontEnd, poses: np.ndarray, cloud: Callable[[int], icp.ScanCloud], i: int, j: int, sigma: float,
    config: BackendConfig,
) -> tuple[np.ndarray, np.ndarray, int, float] | None:
    """``(rel_pose, cov, inliers, rmse)`` of ``j`` in ``i``'s frame, or None when rejected."""
    n = len(frontend)
    h = config.scan_loop_submap_scans
    near = [m for m in range(max(i - h, 0), min(i + h, n - 1) + 1)
            if abs(int(frontend.stamp_ns[m]) - int(frontend.stamp_ns[j])) >= config.loop_min_separation_s * 1e9]
    # the submap in the frame where the front-end puts j: identity is the front-end's guess
    target = icp.merge_clouds([cloud(m) for m in near], [relative(poses[j], poses[m]) for m in near],
                              voxel_m=config.scan_loop_voxel_m)
    source = cloud(j)
    window = float(np.clip(3.0 * sigma, config.scan_loop_window_m, config.scan_loop_max_radius_m))
    yaw_window = min(math.pi, max(math.radians(config.scan_loop_yaw_window_deg),
                                  3.0 * math.sqrt(max(_yaw_var(frontend, i, j), 0.0))))
    dists = list(config.scan_loop_distances_m)
    res = icp.register_search(
        target, source, priors=[np.zeros(3)], distances_m=dists, iterations=config.scan_loop_icp_iterations,
        sigma_m=config.scan_loop_sigma_m, window_m=window, yaw_window_rad=yaw_window,
        yaw_step_rad=math.radians(config.scan_loop_yaw_step_deg), grid_m=config.scan_loop_grid_m,
        n_best=config.scan_loop_candidates, effective_points=config.scan_loop_effective_points,
        min_points=config.scan_loop_min_points,
    )
    if not res.ok or res.rmse_m > config.scan_loop_max_rmse_m:
        return None
    src_share, map_share = _overlap(target, source, res.rel_pose, dists[-1])
    log.debug("scan loop %d-%d: overlap %.2f/%.2f rmse %.3f", i, j, src_share, map_share, res.rmse_m)
    if src_share < config.scan_loop_min_overlap or map_share < config.scan_loop_min_map_overlap:
        return None
    # a corridor: the point-to-line information of the translation is nearly singular
    info = submap.line_information(target, source, res.rel_pose, res.matches)
    w = np.linalg.eigvalsh(np.linalg.inv(info + np.eye(3) * 1e-6)[:2, :2])
    if w[1] > config.scan_loop_max_degeneracy * max(w[0], 1e-12):
        return None
    delta = res.rel_pose
    rel = compose(relative(poses[i], poses[j]), delta)
    rel[2] = float(wrap_angle(rel[2]))
    # the covariance from the point-to-line information, as the front-end's steps on sparse
    # logs, in GTSAM's Pose2 convention (on the right of delta, so on the right of rel too:
    # rel ∘ exp(ξ) = prior ∘ delta ∘ exp(ξ))
    cov = submap.line_covariance(target, source, res, sigma_m=config.scan_loop_sigma_m,
                                 effective_points=config.scan_loop_effective_points)
    return rel, cov, int(res.inliers), float(res.rmse_m)


def _yaw_var(frontend: FrontEnd, i: int, j: int) -> float:
    c = np.asarray(frontend.odom_cov, float)[i:j, 2, 2]
    return float(np.sum(c[np.isfinite(c)]))


def _overlap(target: icp.ScanCloud, source: icp.ScanCloud, pose: np.ndarray, dist: float) -> tuple[float, float]:
    """Share of the source's points with a target point within ``dist`` once moved by
    ``pose``, and share of the target's points within the source's reach (its bounding
    radius) that have a source point within ``dist``."""
    moved = source.xy @ np.array([[math.cos(pose[2]), math.sin(pose[2])], [-math.sin(pose[2]), math.cos(pose[2])]]) + pose[:2]
    d_src, _ = spatial.cKDTree(target.xy).query(moved, distance_upper_bound=dist)
    reach = float(np.max(np.linalg.norm(source.xy, axis=1))) if len(source) else 0.0
    seen = target.xy[np.linalg.norm(target.xy - pose[:2], axis=1) <= reach]
    if len(seen) == 0:
        return float(np.mean(np.isfinite(d_src))), 0.0
    d_tgt, _ = spatial.cKDTree(moved).query(seen, distance_upper_bound=dist)
    return float(np.mean(np.isfinite(d_src))), float(np.mean(np.isfinite(d_tgt)))


def research_scan_loops(
    frontend: FrontEnd,
    scans: Sequence[np.ndarray],
    config: BackendConfig,
    poses: np.ndarray,
    loops: Sequence[LoopCandidate],
) -> tuple[LoopCandidate, ...]:
    """The scan-verified loops found again on improved ``poses`` ``(K, 3)`` (a global solution):
    the revisits the front-end's drift put outside the search come within it, and a submap
    placed on the corrected poses matches where the drifted one did not. Pairs ``(i, j)``
    already among ``loops`` are left out; the new ones are numbered after them."""
    from dataclasses import replace

    moved = replace(frontend, poses=np.asarray(poses, float))
    have = {(lp.i, lp.j) for lp in loops}
    more = detect_scan_loops(moved, scans, config, first_id=len(loops))
    new = [lp for lp in more if (lp.i, lp.j) not in have]
    return tuple(replace(lp, id=len(loops) + n) for n, lp in enumerate(new))
