"""Map-quality figures without ground truth, and errors against it when the log has it.

Real flights have no ground truth; the paper judged its maps by eye (Fig. 10–13). These figures
put numbers on what the eye sees, on any trajectory, so the front-end, windowed, global and
reviewed maps of one flight can be compared side by side (lower is better for all of them):

* ``contour_spread_m`` — median RMS distance of the points near each tree to its circle: a
  consistent map draws each stem as one thin ring, a drifting one as a smear;
* ``duplicate_stems`` — pairs of trees closer than the sum of their radii plus a gap, but not
  the same circle: two real trunks cannot overlap, so this is one stem mapped twice at
  different places (a missing or wrong loop closure);
* ``revisit_nn_m`` — mean distance from a point to the nearest point of a scan taken at least
  10 s apart: surfaces seen again on a later pass coincide in a consistent map;
* ``point_entropy_bits`` — entropy of the points' histogram on the occupancy-grid cells: a sharp
  map puts the same points in fewer cells;
* ``hit_cells`` (with a grid) — number of occupancy-grid cells any scan hit: the same surfaces
  cover fewer cells when they are drawn once.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview.config import MapsConfig
from mapreview.geometry import align_se2, interpolate_poses, trajectory_errors, transform_points
from mapreview.lazy import lazy_module
from mapreview.maps.neighbours import points_in_balls
from mapreview.maps.occupancy import OccupancyGrid
from mapreview.maps.project import spatial_order
from mapreview.types import Flight, FrontEnd, MapCloud, PoseGraph, Solution, TreeInventory

if TYPE_CHECKING:
    from scipy import optimize, spatial
else:
    optimize = lazy_module("scipy.optimize")
    spatial = lazy_module("scipy.spatial")

log = logging.getLogger(__name__)

_NN_SAMPLES = 20_000
_NN_K = 48
_NN_K_FIRST = 8  # most samples find a point of another pass among their 8 nearest


def map_kdtree(cloud: MapCloud) -> spatial.cKDTree | None:
    """The ``cKDTree`` of the cloud's x-y that the revisit distance asks (None for
    an empty cloud). Built unbalanced, without shrinking the nodes to their points and with 32
    points a leaf (SciPy's default 16), which takes a third of the default build on a map's
    ~10^6 points; the queries answer the same (exact searches)."""
    if len(cloud) == 0:
        return None
    return spatial.cKDTree(cloud.xyz_m[:, :2].astype(np.float64), leafsize=32, balanced_tree=False, compact_nodes=False)


def _first_other(
    tree: spatial.cKDTree, xy: np.ndarray, stamp_ns: np.ndarray, q: np.ndarray, k: int, gap_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest of the ``k`` nearest neighbours of each ``xy[q]`` whose stamp is
    at least ``gap_ns`` away (NaN when none is), and whether there was one."""
    dist_q, nbr = tree.query(xy[q], k=k)
    dist = np.asarray(dist_q).reshape(q.size, k)  # scipy-stubs: scalar-or-array
    nbr = np.asarray(nbr).reshape(q.size, k)
    other = np.abs(stamp_ns[nbr] - stamp_ns[q][:, None]) >= gap_ns
    first = np.argmax(other, axis=1)
    has = other.any(axis=1)
    return np.where(has, dist[np.arange(q.size), first], np.nan), has


def contour_spreads(cloud: MapCloud, inventory: TreeInventory, *, gate_m: float) -> np.ndarray:
    """``(L,)`` RMS distance (m) of the cloud's points within ``gate_m`` of each tree's circle to
    that circle (NaN for a tree with fewer than 3 such points). All keyframes count. The points
    come from :func:`~mapreview.maps.neighbours.points_in_balls` (ascending, as SciPy's
    ``query_ball_point`` lists them, so each mean adds them in the same order)."""
    n = len(inventory)
    out = np.full(n, np.nan)
    if n == 0 or len(cloud) == 0:
        return out
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    indptr, idx = points_in_balls(xy, inventory.xy_m, inventory.radius_m + gate_m)
    tree_of = np.repeat(np.arange(n), np.diff(indptr))
    d = np.hypot(*(xy[idx] - inventory.xy_m[tree_of]).T) - inventory.radius_m[tree_of]
    keep = np.abs(d) <= gate_m
    d, tree_of = d[keep], tree_of[keep]
    bounds = np.searchsorted(tree_of, np.arange(n + 1))
    for i in np.flatnonzero(np.diff(bounds) >= 3):
        di = d[bounds[i] : bounds[i + 1]]
        out[i] = float(np.sqrt(np.mean(di * di)))
    return out


def duplicate_pairs(inventory: TreeInventory, *, gap_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(P, 2)`` of trees that overlap (centre distance below ``r_i + r_j + gap_m``) but
    are not the same circle, and pairs ``(Q, 2)`` that coincide (centre distance below half the
    smaller radius, at least 5 cm): one stem held twice by the graph but mapped consistently."""
    n = len(inventory)
    if n < 2:
        return np.zeros((0, 2), int), np.zeros((0, 2), int)
    r = inventory.radius_m
    pairs = spatial.cKDTree(inventory.xy_m).query_pairs(r=2 * float(np.max(r)) + gap_m, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((0, 2), int), np.zeros((0, 2), int)
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.hypot(*(inventory.xy_m[i] - inventory.xy_m[j]).T)
    same = d < np.maximum(0.5 * np.minimum(r[i], r[j]), 0.05)
    overlap = d < r[i] + r[j] + gap_m
    return pairs[overlap & ~same], pairs[same]


def revisit_nn(
    cloud: MapCloud, *, min_gap_s: float = 10.0, samples: int = _NN_SAMPLES, seed: int = 0,
    kdtree: spatial.cKDTree | None = None,
) -> float:
    """Mean distance (m, in the x-y plane) from a sample of points to the nearest point of a
    scan taken at least ``min_gap_s`` earlier or later (points with none among their
    ``_NN_K`` nearest neighbours are left out).

    Consecutive scans sit on nearly the same poses on any trajectory, so only returns of the
    same surface seen again later (a revisit, a loop) tell a consistent map from a drifting one.
    """
    if len(cloud) < 2:
        return float("nan")
    xy = cloud.xyz_m[:, :2].astype(np.float64)
    rng = np.random.default_rng(seed)
    q = rng.choice(len(cloud), size=min(samples, len(cloud)), replace=False)
    k = min(_NN_K, len(cloud))
    gap_ns = int(min_gap_s * 1e9)
    dist = np.full(q.size, np.nan)
    has = np.zeros(q.size, bool)
    # a sample closer than the gap to both ends of the flight has no point of another pass at
    # all (every sample of a flight shorter than the gap): it is not queried
    t = cloud.stamp_ns[q]
    ask = np.flatnonzero((t - cloud.stamp_ns.min() >= gap_ns) | (cloud.stamp_ns.max() - t >= gap_ns))
    if ask.size:
        # asked in the order of half-metre cells: neighbouring queries walk the same branches
        # of the tree (each answer is the same in any order; half the query time)
        ask = ask[spatial_order(xy[q[ask]], 0.5)]
        tree = kdtree if kdtree is not None else spatial.cKDTree(xy)
        # the same answer as one query of k neighbours: the nearest point of another pass among
        # the first few is the nearest among the k; only the samples without one ask for all k
        dist[ask], has[ask] = _first_other(tree, xy, cloud.stamp_ns, q[ask], min(_NN_K_FIRST, k), gap_ns)
        rest = ask[~has[ask]]
        if k > _NN_K_FIRST and rest.size:
            dist[rest], has[rest] = _first_other(tree, xy, cloud.stamp_ns, q[rest], k, gap_ns)
    if not has.any():
        return float("nan")
    return float(np.mean(dist[has]))


def point_entropy(cloud: MapCloud, cell_m: float) -> float:
    """Entropy (bits) of the distribution of points over ``cell_m`` cells of the x-y plane."""
    if len(cloud) == 0:
        return float("nan")
    cells = np.floor(cloud.xyz_m[:, :2].astype(np.float64) / cell_m).astype(np.int64)
    # one integer per cell, ordered as the (x, y) rows are: the counts come in the same order
    cells[:, 0] -= cells[:, 0].min()  # column by column: the same as cells.min(axis=0), faster
    cells[:, 1] -= cells[:, 1].min()
    _, counts = np.unique(cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1], return_counts=True)
    p = counts / counts.sum()
    return float(-(p * np.log2(p)).sum())


def map_quality(
    cloud: MapCloud,
    inventory: TreeInventory,
    *,
    grid: OccupancyGrid | None = None,
    config: MapsConfig | None = None,
    hit_cells: int | None = None,
    kdtree: spatial.cKDTree | None = None,
) -> dict[str, Any]:
    """The figures of the module docstring for one map (a JSON-ready dict; lower is better).

    Compare clouds built the same way (all raw, or all cleaned with the same options).
    ``hit_cells`` comes from ``grid`` or is given (:func:`~mapreview.maps.occupancy.hit_cell_count`);
    ``kdtree`` may pass the ``cKDTree`` of the cloud's x-y already built.
    """
    config = config or MapsConfig()
    if len(cloud) == 0:
        kdtree = None
    spread = contour_spreads(cloud, inventory, gate_m=config.tree_gate_m)
    dup, same = duplicate_pairs(inventory, gap_m=config.duplicate_gap_m)
    finite = spread[np.isfinite(spread)]
    out = {
        "trajectory": cloud.trajectory,
        "points": len(cloud),
        "trees": len(inventory),
        "trees_measured": int(finite.size),
        "contour_spread_m": float(np.median(finite)) if finite.size else float("nan"),
        "contour_spread_p90_m": float(np.percentile(finite, 90)) if finite.size else float("nan"),
        "duplicate_stems": int(dup.shape[0]),
        "duplicate_pairs": dup.tolist()[:100],
        "coincident_landmarks": int(same.shape[0]),
        "revisit_nn_m": revisit_nn(cloud, kdtree=kdtree),
        "point_entropy_bits": point_entropy(cloud, config.grid_resolution_m),
    }
    if grid is not None:
        hit_cells = int(np.count_nonzero(grid.hits))
    if hit_cells is not None:
        out["hit_cells"] = int(hit_cells)
    return out


def truth_at(flight: Flight, stamp_ns: np.ndarray) -> np.ndarray | None:
    """``(K, 3)`` ground-truth planar poses interpolated at ``stamp_ns`` (None without truth)."""
    truth = flight.truth
    if truth is None or len(truth) < 2:
        return None
    q = np.clip(np.asarray(stamp_ns, np.int64), truth.stamp_ns[0], truth.stamp_ns[-1])
    return interpolate_poses(truth.stamp_ns, truth.poses2d, q)


def truth_errors(
    flight: Flight,
    frontend: FrontEnd,
    graph: PoseGraph,
    solution: Solution,
    *,
    inventory: TreeInventory | None = None,
    gate_m: float = 0.1,
) -> dict[str, Any]:
    """Errors of ``solution`` against the log's ground truth; ``{}`` when it has none.

    Trajectory: :func:`mapreview.geometry.trajectory_errors` against the truth interpolated at
    the keyframe stamps. Trees (when ``flight.truth_trees`` is present): the map is aligned on
    the truth with the trajectory's SE(2) alignment, then every mapped tree is associated with
    the nearest true tree when its centre lies inside that stem (or within ``gate_m`` of the
    centre of a thinner one). Several landmarks may hold one stem (e.g. one per pass before a
    loop is closed); a landmark inside no stem is ``not_trees`` (branches, bushes). Positions
    come from ``inventory`` when given (else the solution's landmarks), and so do radii (else
    the graph's). ``detected`` counts the true trees with at least one mapped tree, and
    ``one_to_one_rmse_m`` is the RMSE of the Hungarian assignment (one landmark per tree).
    """
    del frontend  # keyframe stamps are the graph's nodes
    ref = truth_at(flight, graph.stamp_ns)
    if ref is None:
        return {}
    est = np.asarray(solution.poses, float)
    out: dict[str, Any] = {"trajectory": trajectory_errors(est, ref)}
    trees = flight.truth_trees
    if trees is None or len(trees) == 0:
        return out
    align = align_se2(est, ref)
    xy = inventory.xy_m if inventory is not None else np.asarray(solution.landmark_xy, float)
    radius = inventory.radius_m if inventory is not None else np.asarray(graph.landmark_radius_m, float)
    nan = float("nan")
    if xy.shape[0] == 0:
        out["trees"] = {"mapped": 0, "true": len(trees), "matched": 0, "detected": 0}
        return out
    xy_w = transform_points(align, xy)
    cost = np.hypot(xy_w[:, None, 0] - trees.xy_m[None, :, 0], xy_w[:, None, 1] - trees.xy_m[None, :, 1])
    nearest = np.argmin(cost, axis=1)
    d = cost[np.arange(xy.shape[0]), nearest]
    ok = d <= np.maximum(trees.radius_m[nearest], gate_m)
    d, which = d[ok], nearest[ok]
    dr = radius[ok] - trees.radius_m[which]
    rows, cols = optimize.linear_sum_assignment(cost)
    one = cost[rows, cols]
    one = one[one <= np.maximum(trees.radius_m[cols], gate_m)]
    out["trees"] = {
        "mapped": int(xy.shape[0]),
        "true": len(trees),
        "matched": int(ok.sum()),
        "not_trees": int((~ok).sum()),
        "detected": int(np.unique(which).size),
        "position_rmse_m": float(np.sqrt(np.mean(d * d))) if d.size else nan,
        "position_median_m": float(np.median(d)) if d.size else nan,
        "position_max_m": float(d.max()) if d.size else nan,
        "diameter_mae_m": float(np.mean(np.abs(2 * dr))) if d.size else nan,
        "diameter_median_abs_m": float(np.median(np.abs(2 * dr))) if d.size else nan,
        "diameter_bias_m": float(np.mean(2 * dr)) if d.size else nan,
        "one_to_one_rmse_m": float(np.sqrt(np.mean(one * one))) if one.size else nan,
        "gate_m": gate_m,
    }
    out["tree_rmse_m"] = out["trees"]["position_rmse_m"]  # the headline figure, flat for report.json
    return out
