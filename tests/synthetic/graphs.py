"""Pose graphs and front-end outputs with known answers, for the back-end's tests and benchmarks.

:func:`synthetic_flight` flies a known loop through a known forest and produces the
:class:`~mapreview.types.FrontEnd` a front-end would: noisy, slightly biased odometry composed
into drifting poses, and noisy tree centres in the body frame, with the true tree of each
feature kept for checking the association. :func:`synthetic_pose_graph` makes large pose graphs
(lawn-mower pattern, loops between neighbouring rows) for scaling measurements.
:func:`corridor_graph` drives along a corridor of stems (optionally a moving one or a wrong
association) for the landmark-screening tests.
These generate data; they are not a substitute for the front-end.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from mapreview.backend.loops import odom_disagreement
from mapreview.geometry import compose, inverse, relative, rot2, transform_points, wrap_angle
from mapreview.types import FrontEnd, LoopCandidate, Matcher, PoseGraph, TreeFeatures


@dataclass(frozen=True)
class SyntheticFlight:
    """``frontend`` as a front-end would give it; ``truth`` ``(K, 3)`` true keyframe poses;
    ``trees_xy`` ``(T, 2)`` and ``trees_radius_m`` ``(T,)`` the true forest;
    ``feature_tree`` per keyframe ``(F,)`` the true tree index of each feature."""

    frontend: FrontEnd
    truth: np.ndarray
    trees_xy: np.ndarray
    trees_radius_m: np.ndarray
    feature_tree: tuple[np.ndarray, ...]


def loop_path(
    n: int, *, size_m: tuple[float, float] = (30.0, 20.0), laps: float = 1.5
) -> np.ndarray:
    """``(n, 3)`` poses on a rounded rectangle flown ``laps`` times, heading along the path."""
    w, h = size_m
    r = 4.0
    # arc-length parametrisation of a rounded rectangle with corner radius r
    straight = [w - 2 * r, h - 2 * r, w - 2 * r, h - 2 * r]
    perim = sum(straight) + 2 * np.pi * r
    s = np.linspace(0.0, laps * perim, n) % perim
    out = np.zeros((n, 3))
    starts = [(r, 0.0, 0.0), (w, r, np.pi / 2), (w - r, h, np.pi), (0.0, h - r, -np.pi / 2)]
    corners = [(w - r, r), (w - r, h - r), (r, h - r), (r, r)]
    seg = np.array([[straight[q], np.pi / 2 * r] for q in range(4)]).ravel()
    edges = np.concatenate([[0.0], np.cumsum(seg)])
    for n_, si in enumerate(s):
        q = min(int(np.searchsorted(edges, si, side="right") - 1), 7)
        d = si - edges[q]
        side = q // 2
        x0, y0, yaw0 = starts[side]
        if q % 2 == 0:  # straight
            out[n_] = [x0 + d * np.cos(yaw0), y0 + d * np.sin(yaw0), yaw0]
        else:  # quarter arc, counter-clockwise
            cx, cy = corners[side]
            a = yaw0 - np.pi / 2 + d / r
            out[n_] = [cx + r * np.cos(a), cy + r * np.sin(a), wrap_angle(yaw0 + d / r)]
    return out


def random_forest(
    rng: np.random.Generator,
    area: tuple[float, float, float, float],
    n: int,
    *,
    min_spacing_m: float = 2.5,
    keep_out: np.ndarray | None = None,
    keep_out_m: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 2)`` tree centres (Poisson-disc by rejection) and ``(T,)`` radii 0.05–0.4 m."""
    x0, y0, x1, y1 = area
    pts: list[np.ndarray] = []
    path_tree = cKDTree(keep_out[:, :2]) if keep_out is not None else None
    for _ in range(n * 50):
        p = rng.uniform([x0, y0], [x1, y1])
        if pts and np.min(np.linalg.norm(np.array(pts) - p, axis=1)) < min_spacing_m:
            continue
        if path_tree is not None and path_tree.query(p)[0] < keep_out_m:
            continue
        pts.append(p)
        if len(pts) >= n:
            break
    return np.array(pts), rng.uniform(0.05, 0.4, len(pts))


def synthetic_flight(
    seed: int = 0,
    *,
    n_keyframes: int = 300,
    duration_s: float = 150.0,
    n_trees: int = 80,
    range_m: float = 15.0,
    fov_deg: float = 270.0,
    odom_sigma: tuple[float, float, float] = (0.01, 0.01, 0.002),
    odom_bias: tuple[float, float, float] = (0.0, 0.002, 0.001),
    feature_sigma_m: float = 0.02,
    laps: float = 1.5,
) -> SyntheticFlight:
    """A loop flight (``laps`` laps of a 30 × 20 m rounded rectangle) in a random forest.

    Odometry per keyframe step: truth plus Gaussian noise of ``odom_sigma`` (x, y, yaw) plus a
    constant ``odom_bias``, whose covariance it reports honestly as ``diag(odom_sigma²)`` (the
    bias is what the back-end must remove). Features: every tree within ``range_m`` and the
    field of view, centre noise ``feature_sigma_m · (1 + r/10)``.
    """
    rng = np.random.default_rng(seed)
    truth = loop_path(n_keyframes, laps=laps)
    trees, radius = random_forest(rng, (-10.0, -10.0, 40.0, 30.0), n_trees, keep_out=truth)
    stamps = (np.arange(n_keyframes) * (duration_s / max(n_keyframes - 1, 1)) * 1e9).astype(
        np.int64
    )
    sig = np.asarray(odom_sigma, float)
    rel_true = relative(truth[:-1], truth[1:])
    odom = rel_true + rng.normal(0.0, 1.0, rel_true.shape) * sig + np.asarray(odom_bias, float)
    odom[:, 2] = wrap_angle(odom[:, 2])
    poses = np.zeros_like(truth)
    poses[0] = truth[0]
    for k in range(1, n_keyframes):
        poses[k] = compose(poses[k - 1], odom[k - 1])
    feats, ftree = [], []
    half_fov = np.radians(fov_deg) / 2
    for k in range(n_keyframes):
        body = (trees - truth[k, :2]) @ rot2(truth[k, 2])  # world -> body: R^T (p - t)
        r = np.linalg.norm(body, axis=1)
        bearing = np.arctan2(body[:, 1], body[:, 0])
        vis = np.flatnonzero((r < range_m) & (np.abs(bearing) <= half_fov) & (r > 0.5))
        s = feature_sigma_m * (1.0 + r[vis] / 10.0)
        xy = body[vis] + rng.normal(0.0, 1.0, (len(vis), 2)) * s[:, None]
        feats.append(
            TreeFeatures(
                xy_m=xy,
                radius_m=radius[vis] + rng.normal(0.0, 0.01, len(vis)),
                cov_xy=(s**2)[:, None, None] * np.eye(2),
                n_points=np.full(len(vis), 20, dtype=np.int32),
                beam_span=np.zeros((len(vis), 2), dtype=np.int32),
            )
        )
        ftree.append(vis)
    frontend = FrontEnd(
        stamp_ns=stamps,
        scan_index=np.arange(n_keyframes),
        poses=poses,
        z_m=np.full(n_keyframes, 1.5),
        features=tuple(feats),
        odom_rel=odom,
        odom_cov=np.tile(np.diag(sig**2), (n_keyframes - 1, 1, 1)),
        matcher=np.array([Matcher.FIRST.value] + [Matcher.FEATURES.value] * (n_keyframes - 1)),
        inliers=np.array([len(f) for f in feats]),
        residual_m=np.full(n_keyframes, feature_sigma_m),
        state_stamp_ns=stamps.copy(),
        state=np.column_stack(
            [poses[:, :2], np.full(n_keyframes, 1.5), np.zeros((n_keyframes, 3))]
        ),
    )
    return SyntheticFlight(frontend, truth, trees, radius, tuple(ftree))


def false_loops(
    graph: PoseGraph,
    fraction: float,
    rng: np.random.Generator,
    *,
    min_offset_m: float = 1.5,
    max_offset_m: float = 5.0,
    search_radius_m: float = 8.0,
    min_separation: int = 20,
) -> tuple[LoopCandidate, ...]:
    """``fraction × len(graph.loops)`` plausible false candidates between keyframes that are
    near each other on the initial estimate, claiming a relative pose off by 1.5–5 m (a tree
    spacing: what a similar-looking patch of forest gives) and up to 20°, with a confident
    covariance. Marked ``injected=True``; ids continue after the graph's."""
    n = int(round(fraction * len(graph.loops)))
    tree = cKDTree(graph.initial[:, :2])
    start = max((lp.id for lp in graph.loops), default=-1) + 1
    out: list[LoopCandidate] = []
    cov = np.diag([0.02**2, 0.02**2, 0.005**2])
    while len(out) < n:
        j = int(rng.integers(min_separation, graph.n_poses))
        near = [
            i
            for i in tree.query_ball_point(graph.initial[j, :2], search_radius_m)
            if i < j - min_separation
        ]
        if not near:
            continue
        i = int(rng.choice(near))
        odom = relative(graph.initial[i], graph.initial[j])
        ang = rng.uniform(-np.pi, np.pi)
        off = rng.uniform(min_offset_m, max_offset_m)
        rel = odom + np.array(
            [off * np.cos(ang), off * np.sin(ang), np.radians(rng.uniform(-20, 20))]
        )
        rel[2] = wrap_angle(rel[2])
        out.append(
            injected_loop(graph, start + len(out), i, j, rel, cov, inliers=6, rmse_m=0.05, disagreement=odom_disagreement(rel, odom))
        )
    return tuple(out)


def injected_loop(
    graph: PoseGraph,
    loop_id: int,
    i: int,
    j: int,
    rel: np.ndarray,
    cov: np.ndarray,
    *,
    inliers: int,
    rmse_m: float,
    disagreement: np.ndarray,
) -> LoopCandidate:
    """A false loop candidate ``loop_id`` between keyframes ``i`` and ``j`` of ``graph``
    claiming ``rel`` with covariance ``cov``, without matched trees, marked ``injected``."""
    return LoopCandidate(
        id=loop_id,
        i=i,
        j=j,
        stamp_i_ns=int(graph.stamp_ns[i]),
        stamp_j_ns=int(graph.stamp_ns[j]),
        rel_pose=rel,
        cov=cov,
        matches=np.zeros((0, 2), dtype=np.int64),
        inliers=inliers,
        rmse_m=rmse_m,
        odom_disagreement=disagreement,
        injected=True,
    )


def synthetic_pose_graph(
    n: int,
    seed: int = 0,
    *,
    row_m: float = 50.0,
    step_m: float = 0.5,
    spacing_m: float = 4.0,
    loop_every: int = 20,
    odom_sigma: tuple[float, float, float] = (0.02, 0.02, 0.002),
    loop_sigma: tuple[float, float, float] = (0.05, 0.05, 0.01),
) -> tuple[PoseGraph, np.ndarray]:
    """A lawn-mower flight of ``n`` keyframes (rows ``row_m`` long, ``spacing_m`` apart) with
    noisy odometry and, every ``loop_every`` keyframes, a true loop to the nearest keyframe of the
    previous row. Returns the graph and the ``(n, 3)`` truth."""
    rng = np.random.default_rng(seed)
    per_row = int(row_m / step_m)
    k = np.arange(n)
    row, col = k // per_row, k % per_row
    x = np.where(row % 2 == 0, col, per_row - 1 - col) * step_m
    y = row * spacing_m
    yaw = np.where(row % 2 == 0, 0.0, np.pi)
    truth = np.column_stack([x, y, yaw]).astype(float)
    sig = np.asarray(odom_sigma, float)
    rel = relative(truth[:-1], truth[1:])
    odom = rel + rng.normal(0.0, 1.0, rel.shape) * sig
    init = np.zeros_like(truth)
    init[0] = truth[0]
    # dead reckoning by a prefix product would need a loop as well; compose in chunks of numpy
    for q in range(1, n):
        init[q] = compose(init[q - 1], odom[q - 1])
    loops = []
    lsig = np.asarray(loop_sigma, float)
    for j in range(per_row, n, loop_every):
        i = int(row[j] * per_row - 1 - col[j])  # same x on the previous row (boustrophedon)
        if i < 0 or i >= j:
            continue
        z = relative(truth[i], truth[j]) + rng.normal(0.0, 1.0, 3) * lsig
        loops.append(
            LoopCandidate(
                id=len(loops),
                i=i,
                j=j,
                stamp_i_ns=int(i * 1e8),
                stamp_j_ns=int(j * 1e8),
                rel_pose=z,
                cov=np.diag(lsig**2),
                matches=np.zeros((0, 2), dtype=np.int64),
                inliers=10,
                rmse_m=0.03,
                odom_disagreement=odom_disagreement(z, relative(init[i], init[j])),
            )
        )
    graph = PoseGraph(
        stamp_ns=(k * 100_000_000).astype(np.int64),
        initial=init,
        z_m=np.full(n, 1.5),
        odom_from=k[:-1].copy(),
        odom_to=k[1:].copy(),
        odom_rel=odom,
        odom_cov=np.tile(np.diag(sig**2), (n - 1, 1, 1)),
        landmark_xy=np.zeros((0, 2)),
        landmark_radius_m=np.zeros(0),
        obs_pose=np.zeros(0, dtype=np.int64),
        obs_landmark=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
        obs_cov=np.zeros((0, 2, 2)),
        loops=tuple(loops),
    )
    return graph, truth


def transformed(graph: PoseGraph, T: np.ndarray) -> PoseGraph:
    """The graph moved rigidly by ``T`` ``(3,)``: initial poses and landmarks; relative
    measurements are frame-invariant and stay."""
    lm = transform_points(T, graph.landmark_xy) if len(graph.landmark_xy) else graph.landmark_xy
    return replace(graph, initial=compose(T, graph.initial), landmark_xy=lm)


# --------------------------------------------------------------------------------------------
# a corridor of stems, for landmark screening

DT_S = 0.1
ODOM_SIGMA = np.array([0.01, 0.01, 0.002])
OBS_SIGMA_M = 0.01


def corridor_graph(
    seed: int = 0,
    *,
    mover_speed_mps: float | None = None,
    jump_m: float = 0.0,
    obs_sigma_m: float = OBS_SIGMA_M,
    claimed_sigma_m: float = OBS_SIGMA_M,
    stem_step_m: float = 1.5,
    k: int = 150,
):
    """A 15 m straight flight at 1 m/s past two rows of stems; drifting odometry. Optionally a
    mover that goes alongside the vehicle (tracked as a landmark, like the car of the datmo
    logs), and a landmark whose second half of observations is of a stem ``jump_m`` away (a
    wrong association). Observations carry ``obs_sigma_m`` noise but claim ``claimed_sigma_m``.
    Returns (graph, truth poses, landmark index of the mover, of the jumper)."""
    rng = np.random.default_rng(seed)
    t = np.arange(k) * DT_S
    truth = np.column_stack([t * 1.0, 0.2 * np.sin(0.3 * t), 0.05 * np.sin(0.2 * t)])
    rel = np.array([relative(truth[i], truth[i + 1]) for i in range(k - 1)])
    odom = rel + rng.normal(0.0, 1.0, rel.shape) * ODOM_SIGMA + np.array([0.0, 0.0, 0.0015])
    fe = [truth[0]]
    for r in odom:
        fe.append(compose(fe[-1], r))
    fe = np.array(fe)
    stems = [np.array([x, y]) for x in np.arange(0.0, 16.0, stem_step_m) for y in (-3.0, 3.0)]
    obs_pose, obs_lm, obs_xy = [], [], []

    def observe(kf: int, lm: int, world_xy: np.ndarray) -> None:
        body = transform_points(inverse(truth[kf]), world_xy[None])[0]
        if np.hypot(*body) < 6.0:
            obs_pose.append(kf)
            obs_lm.append(lm)
            obs_xy.append(body + rng.normal(0.0, obs_sigma_m, 2))

    for kf in range(k):
        for lm, p in enumerate(stems):
            observe(kf, lm, p)
    n = len(stems)
    mover = jumper = None
    if mover_speed_mps is not None:
        mover = n
        n += 1
        for kf in range(k):
            observe(kf, mover, np.array([1.5 + mover_speed_mps * t[kf], 1.2]))
    if jump_m:
        jumper = n
        n += 1
        seen = [kf for kf in range(k) if abs(truth[kf, 0] - 7.0) < 4.0]
        for kf in seen:
            second = kf >= seen[len(seen) // 2]
            observe(kf, jumper, np.array([7.0 + (jump_m if second else 0.0), -1.5]))
    obs_pose, obs_lm, obs_xy = np.array(obs_pose), np.array(obs_lm), np.array(obs_xy)
    # initial landmark positions: mean of the observations on the front-end poses
    world = np.array([transform_points(fe[p], xy[None])[0] for p, xy in zip(obs_pose, obs_xy, strict=True)])
    lm_xy = np.array([world[obs_lm == i].mean(0) for i in range(n)])
    graph = PoseGraph(
        stamp_ns=(t * 1e9).astype(np.int64),
        initial=fe,
        z_m=np.zeros(k),
        odom_from=np.arange(k - 1),
        odom_to=np.arange(1, k),
        odom_rel=odom,
        odom_cov=np.tile(np.diag(ODOM_SIGMA**2), (k - 1, 1, 1)),
        landmark_xy=lm_xy,
        landmark_radius_m=np.full(n, 0.2),
        obs_pose=obs_pose,
        obs_landmark=obs_lm,
        obs_xy=obs_xy,
        obs_cov=np.tile(np.eye(2) * claimed_sigma_m**2, (len(obs_pose), 1, 1)),
    )
    return graph, truth, mover, jumper
