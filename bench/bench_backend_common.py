"""Inputs shared by the back-end benchmarks: GTSAM's Victoria Park dataset as a PoseGraph."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapreview.geometry import compose, transform_points
from mapreview.types import PoseGraph


def _upper_to_cov(upper: list[float], dim: int) -> np.ndarray:
    cov = np.zeros((dim, dim))
    cov[np.triu_indices(dim)] = upper
    return cov + np.triu(cov, 1).T


def _landmark_cov(xy: np.ndarray, v: list[float]) -> np.ndarray:
    """The x-y covariance whose first-order bearing-range image is GTSAM's ``load2D`` noise for
    a LANDMARK line: bearing std ``sqrt(v1 / 10)``, range std ``sqrt(v1)`` (its reading of the
    three values as an x-y covariance valid at 10 m range)."""
    x, y = float(xy[0]), float(xy[1])
    r = np.hypot(x, y)
    if abs(v[0] - v[2]) >= 1e-4:
        raise ValueError("anisotropic LANDMARK covariances are not used by this dataset")
    br = np.diag([v[0] / 10.0, v[0]])
    jac = np.array([[-y / r**2, x / r**2], [x / r, y / r]])
    jinv = np.linalg.inv(jac)
    return jinv @ br @ jinv.T


def victoria_park_graph(path: str | Path) -> PoseGraph:
    """GTSAM's ``victoria_park.txt`` read as GTSAM's ``load2D`` reads it, so that the errors
    compare: ``ODOMETRY i j dx dy dyaw`` + the upper triangle of its covariance, and
    ``LANDMARK i l dx dy`` + 3 values (the tree in the body frame; noise as in
    :func:`_landmark_cov`). Initial poses by dead reckoning, landmarks at their first
    observation; keyframes at 10 Hz nominal. Also returns nothing GTSAM-specific: the graph is
    plain data for :class:`~mapreview.backend.solver.GlobalSolver`."""
    odom: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
    obs = []
    for line in Path(path).read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "ODOMETRY":
            # pose and landmark ids share one space, so pose ids skip the landmarks' ids
            i, j = int(f[1]), int(f[2])
            v = [float(x) for x in f[3:]]
            odom[i] = (j, np.array(v[:3]), _upper_to_cov(v[3:9], 3))
        elif f[0] == "LANDMARK":
            v = [float(x) for x in f[3:]]
            obs.append(
                (int(f[1]), int(f[2]), np.array(v[:2]), _landmark_cov(np.array(v[:2]), v[2:5]))
            )
    pose_ids = sorted(set(odom) | {e[0] for e in odom.values()})
    pidx = {v: n for n, v in enumerate(pose_ids)}
    k = len(pose_ids)
    chain = [odom[v] for v in pose_ids[:-1]]
    if any(pidx[e[0]] != n + 1 for n, e in enumerate(chain)):
        raise ValueError(f"{path}: odometry is not a chain over the sorted pose ids")
    rel = np.array([e[1] for e in chain])
    cov = np.array([e[2] for e in chain])
    obs = [(pidx[p], lm, xy, c) for p, lm, xy, c in obs]
    init = np.zeros((k, 3))
    for i in range(1, k):
        init[i] = compose(init[i - 1], rel[i - 1])
    lm_ids = sorted({o[1] for o in obs})
    index = {v: n for n, v in enumerate(lm_ids)}
    first: dict[int, np.ndarray] = {}
    for p, lm, xy, _ in obs:
        if lm not in first:
            first[lm] = transform_points(init[p], xy[None])[0]
    return PoseGraph(
        stamp_ns=np.arange(k, dtype=np.int64) * 100_000_000,
        initial=init,
        z_m=np.zeros(k),
        odom_from=np.arange(k - 1),
        odom_to=np.arange(1, k),
        odom_rel=rel,
        odom_cov=cov,
        landmark_xy=np.array([first[v] for v in lm_ids]),
        landmark_radius_m=np.full(len(lm_ids), np.nan),
        obs_pose=np.array([o[0] for o in obs], dtype=np.int64),
        obs_landmark=np.array([index[o[1]] for o in obs], dtype=np.int64),
        obs_xy=np.array([o[2] for o in obs]),
        obs_cov=np.array([o[3] for o in obs]),
    )
