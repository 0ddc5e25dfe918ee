"""The maps' compiled point searches against the SciPy and Open3D calls they replace: the points
within a radius of each circle (``cKDTree.query_ball_point``), the tree gates and contour spreads
built on them (their KD-tree versions, kept here), and the outlier removal on spatially sorted
points (Open3D on the points in their own order)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree
from synthetic.maps import corrupt, make_world, with_poses

from mapreview.config import MapsConfig
from mapreview.geometry import column_bounds
from mapreview.maps import project_scans, support_points, tree_inventory
from mapreview.maps.metrics import contour_spreads
from mapreview.maps.neighbours import points_in_balls
from mapreview.maps.project import downsample, remove_outliers
from mapreview.types import MapCloud, PoseGraph, TreeInventory


def _same_as_kdtree(xy: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> int:
    indptr, indices = points_in_balls(xy, centres, radii)
    for tree in (cKDTree(xy), cKDTree(xy, balanced_tree=False, compact_nodes=False)):
        near = tree.query_ball_point(centres, r=radii)
        for b in range(len(centres)):
            np.testing.assert_array_equal(indices[indptr[b] : indptr[b + 1]], np.asarray(near[b], np.int64))
    return int(indices.size)


@pytest.mark.parametrize("seed", range(4))
def test_points_in_balls_are_the_kd_trees_ball_query(seed: int) -> None:
    """Clustered points with duplicates; balls inside, across and outside the cloud, tiny ones."""
    rng = np.random.default_rng(seed)
    heart = rng.uniform(-30, 30, (40, 2))
    xy = np.concatenate([heart[rng.integers(0, 40, 20_000)] + rng.normal(0, 0.4, (20_000, 2)), rng.uniform(-40, 40, (3000, 2))])
    xy = np.concatenate([xy, xy[:500]]).astype(np.float32).astype(np.float64)  # float32 maps, repeated points
    centres = np.concatenate([heart[:25] + rng.normal(0, 0.2, (25, 2)), rng.uniform(-60, 60, (15, 2))])
    radii = np.concatenate([rng.uniform(0.05, 1.5, 38), [1e-9, 80.0]])
    assert _same_as_kdtree(xy, centres, radii) > 10_000


def test_points_exactly_on_a_ball_count_as_the_kd_tree_counts_them() -> None:
    """A lattice of exact binary fractions: many points at exactly the radius (3-4-5 triangles)."""
    g = np.arange(-40, 41) * 0.25
    xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    centres = np.array([[0.0, 0.0], [0.5, -0.25], [10.0, 10.0], [-9.75, 3.0]])
    radii = np.array([1.25, 2.5, 1.25, 0.75])
    assert _same_as_kdtree(xy, centres, radii) > 40
    assert _same_as_kdtree(xy, centres[:1], radii[:1]) == 81  # x² + y² <= 25 cells: 12 of them on the circle
    empty = points_in_balls(np.zeros((0, 2)), centres, radii)
    assert empty[0].tolist() == [0] * 5 and empty[1].size == 0
    # as SciPy: a NaN radius holds nothing, an infinite one everything, a negative one squared
    assert _same_as_kdtree(xy, centres, np.array([np.nan, np.inf, -1.25, 0.75])) > len(xy)
    assert _same_as_kdtree(xy, centres[:2], np.array([np.nan, np.inf])) == len(xy)


def test_column_bounds_are_numpys_axis_reduction() -> None:
    xy = np.random.default_rng(0).normal(0, 50, (1000, 2))
    lo, hi = column_bounds(xy)
    np.testing.assert_array_equal(lo, xy.min(0))
    np.testing.assert_array_equal(hi, xy.max(0))


def _support_kdtree(cloud: MapCloud, graph: PoseGraph, centres: np.ndarray, radii: np.ndarray, gate_m: float) -> list[np.ndarray]:
    """``support_points`` as it was written on SciPy's ball query, one landmark at a time."""
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    near = cKDTree(xy).query_ball_point(centres, r=radii + gate_m)
    order = np.argsort(graph.obs_landmark, kind="stable")
    bounds = np.searchsorted(graph.obs_landmark[order], np.arange(len(centres) + 1))
    out = []
    for lm in range(len(centres)):
        idx = np.asarray(near[lm], np.int64)
        observers = np.asarray(graph.obs_pose, np.int64)[order[bounds[lm] : bounds[lm + 1]]]
        if idx.size:
            idx = idx[np.isin(cloud.keyframe[idx], observers)]
        if idx.size:
            d = np.hypot(*(xy[idx] - centres[lm]).T)
            idx = np.sort(idx[np.abs(d - radii[lm]) <= gate_m])
        out.append(idx)
    return out


def _spreads_kdtree(cloud: MapCloud, inventory: TreeInventory, gate_m: float) -> np.ndarray:
    """``contour_spreads`` as it was written on SciPy's ball query, one tree at a time."""
    out = np.full(len(inventory), np.nan)
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    near = cKDTree(xy).query_ball_point(inventory.xy_m, r=inventory.radius_m + gate_m)
    for i, idx in enumerate(near):
        if len(idx) < 3:
            continue
        d = np.hypot(*(xy[idx] - inventory.xy_m[i]).T) - inventory.radius_m[i]
        d = d[np.abs(d) <= gate_m]
        if d.size >= 3:
            out[i] = float(np.sqrt(np.mean(d * d)))
    return out


@pytest.mark.parametrize("drift", [False, True])
def test_tree_gates_and_contour_spreads_are_their_kd_tree_versions(drift: bool) -> None:
    world = make_world(seed=3)
    poses = corrupt(world.truth_poses, seed=2, trans_m=0.05) if drift else world.truth_poses
    frontend, sol = with_poses(world, poses, "drift" if drift else "truth")
    cloud = project_scans(world.flight, frontend, sol.poses, trajectory="t")
    centres, radii = np.asarray(sol.landmark_xy, float), np.asarray(world.graph.landmark_radius_m, float)
    for gate in (0.1, 0.3):
        got = support_points(cloud, world.graph, centres, radii, gate_m=gate)
        ref = _support_kdtree(cloud, world.graph, centres, radii, gate)
        assert sum(map(len, got)) > 1000
        for g, r in zip(got, ref, strict=True):
            assert g.dtype == np.int64
            np.testing.assert_array_equal(g, r)
    inventory = tree_inventory(world.graph, sol, cloud)
    spread = contour_spreads(cloud, inventory, gate_m=0.3)
    assert np.isfinite(spread).sum() > 10
    np.testing.assert_array_equal(spread, _spreads_kdtree(cloud, inventory, 0.3))


@pytest.mark.parametrize("method", ["statistical", "radius"])
def test_outlier_removal_keeps_what_open3d_keeps_in_the_clouds_own_order(method: str) -> None:
    world = make_world(seed=4)
    frontend, sol = with_poses(world, corrupt(world.truth_poses, seed=1), "drift")
    cloud = downsample(project_scans(world.flight, frontend, sol.poses, trajectory="d"), MapsConfig().voxel_m)
    n = 16 if method == "statistical" else 4
    got = remove_outliers(cloud, method=method, neighbors=n, std_ratio=1.0, radius_m=0.1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz_m.astype(np.float64)))
    if method == "statistical":
        _, keep = pcd.remove_statistical_outlier(nb_neighbors=16, std_ratio=1.0)
    else:
        _, keep = pcd.remove_radius_outlier(nb_points=n, radius=0.1)
    keep = np.sort(np.asarray(keep, np.int64))
    assert 0 < keep.size < len(cloud)
    np.testing.assert_array_equal(got.xyz_m, cloud.xyz_m[keep])
    np.testing.assert_array_equal(got.stamp_ns, cloud.stamp_ns[keep])
    np.testing.assert_array_equal(got.keyframe, cloud.keyframe[keep])
