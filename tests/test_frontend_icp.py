"""The compiled point-to-line ICP (mapreview.frontend.kernels) against Open3D's own
registration_icp and information matrix on the same clouds: the same pose, correspondences,
RMSE and covariance."""

from __future__ import annotations

import numpy as np
import pytest

from mapreview.frontend import icp


def _room_scan(pose: np.ndarray, n_beams: int, rng: np.random.Generator) -> np.ndarray:
    """Body-frame points of a laser at ``pose`` in a 12 x 8 m room with a pillar, ordered by beam."""
    ang = np.linspace(-2.3, 2.3, n_beams) + pose[2]
    o = pose[:2]
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    best = np.full(n_beams, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, lo, hi in ((0, -6.0, 6.0), (1, -4.0, 4.0)):
            for wall in (lo, hi):
                t = (wall - o[axis]) / d[:, axis]
                best = np.where((t > 0) & (t < best), t, best)
    c, r = np.array([2.0, 1.0]), 0.4
    b = d @ (o - c)
    disc = b * b - (np.sum((o - c) ** 2) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
    rng_m = best + rng.normal(0, 0.01, n_beams)
    w = o + d * rng_m[:, None]
    cy, sy = np.cos(pose[2]), np.sin(pose[2])
    return (w - o) @ np.array([[cy, -sy], [sy, cy]])


def _open3d(target, source, prior, dist, iterations):
    import open3d as o3d

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations)
    res = reg.registration_icp(source.cloud, target.cloud, dist, icp._se2_to_mat(prior),
                               reg.TransformationEstimationPointToPlane(), crit)
    t = np.asarray(res.transformation)
    info6 = np.asarray(reg.get_information_matrix_from_point_clouds(source.cloud, target.cloud, dist, t))
    return (np.array([t[0, 3], t[1, 3], np.arctan2(t[1, 0], t[0, 0])]), np.asarray(res.correspondence_set),
            float(res.inlier_rmse), info6[np.ix_([3, 4, 2], [3, 4, 2])])


@pytest.mark.parametrize("voxel", [0.0, 0.05])
def test_register_matches_open3d_point_to_plane(voxel):
    rng = np.random.default_rng(3)
    a_pose, b_pose = np.array([-1.0, 0.5, 0.1]), np.array([-0.6, 0.3, 0.25])
    target = icp.make_cloud(_room_scan(a_pose, 1081, rng), voxel_m=voxel)
    source = icp.make_cloud(_room_scan(b_pose, 1081, rng), voxel_m=voxel)
    true = icp._planar(np.linalg.inv(icp._se2_to_mat(a_pose)) @ icp._se2_to_mat(b_pose))
    true = np.array([true[0, 3], true[1, 3], np.arctan2(true[1, 0], true[0, 0])])
    for prior, dist in ((np.zeros(3), 0.5), (true + [0.05, -0.04, 0.02], 0.3)):
        res = icp.register(target, source, prior=prior, max_distance_m=dist, iterations=30, sigma_m=0.01)
        pose, corr, rmse, info = _open3d(target, source, prior, dist, 30)
        assert res.ok
        np.testing.assert_allclose(res.rel_pose, pose, atol=1e-8)
        assert abs(res.rmse_m - rmse) < 1e-9
        assert res.inliers == len(corr)
        np.testing.assert_array_equal(np.sort(res.matches[:, 0]), np.sort(corr[:, 0]))
        scale = max(0.01, rmse) ** 2
        cov = np.linalg.inv(info + np.eye(3) * scale) * scale
        np.testing.assert_allclose(res.cov, 0.5 * (cov + cov.T), rtol=1e-6, atol=1e-12)
    # and it registers: the scans' relative pose within a centimetre / a few tenths of a degree
    res = icp.register(target, source, prior=np.zeros(3), max_distance_m=0.5, iterations=30, sigma_m=0.01)
    assert np.abs(res.rel_pose[:2] - true[:2]).max() < 0.01 and abs(res.rel_pose[2] - true[2]) < 0.005


def test_register_refuses_too_few_points():
    few = icp.make_cloud(np.column_stack([np.linspace(0, 1, 10), np.zeros(10)]), voxel_m=0.0)
    empty = icp.make_cloud(np.zeros((0, 2)), voxel_m=0.0)
    for a, b in ((few, few), (empty, empty)):
        res = icp.register(a, b, prior=np.array([0.1, 0.0, 0.0]), max_distance_m=0.3, iterations=10, sigma_m=0.01,
                           min_points=0 if a is empty else 20)
        assert not res.ok and np.allclose(res.rel_pose, [0.1, 0.0, 0.0])


def test_register_on_a_real_log_pair_matches_open3d(real_data):
    from mapreview.config import FrontendConfig
    from mapreview.frontend.features import preprocess
    from mapreview.logs import open_flight

    fl = open_flight(real_data / "cartographer_backpack_2d_tiny.bag")
    clean = preprocess(fl.scan.ranges_m[:40], fl.scan.geometry, FrontendConfig())
    lp = np.zeros(3)
    clouds = [icp.make_cloud(icp.scan_points(clean[i], fl.scan.geometry.angles_rad, lp), voxel_m=0.05) for i in (0, 10, 39)]
    for t, s in ((0, 1), (1, 2), (0, 2)):
        res = icp.register(clouds[t], clouds[s], prior=np.zeros(3), max_distance_m=0.3, iterations=30, sigma_m=0.01)
        pose, corr, rmse, _ = _open3d(clouds[t], clouds[s], np.zeros(3), 0.3, 30)
        assert res.ok and res.inliers == len(corr) > 200
        np.testing.assert_allclose(res.rel_pose, pose, atol=1e-8)
