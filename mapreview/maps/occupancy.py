"""Occupancy grid of a flight on one trajectory: log-odds ray casting, ROS map_server convention.

Each keyframe's scan is rasterised: every beam is a line from the laser to one cell short of its
return (OpenCV's 8-connected ``cv2.line``, compiled with numba in
:func:`mapreview.maps.kernels.cast_rays`; :func:`grid_counts_reference` is the OpenCV version it
is tested against); the cells it crosses are free, the cell of the return occupied. Beams without a return (``+inf``) clear space up to
the free range; erroneous beams (NaN, too close) clear nothing. Each scan counts at most once per cell, then the log-odds of a cell is
``hits · l_hit + passes · l_free`` (clamped).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview.config import MapsConfig
from mapreview.errors import ExportError
from mapreview.geometry import column_bounds, compose
from mapreview.lazy import lazy_module
from mapreview.maps.kernels import cast_into
from mapreview.maps.project import _check_poses, laser_in_body
from mapreview.types import Flight, FrontEnd

if TYPE_CHECKING:
    import cv2
else:
    cv2 = lazy_module("cv2")

# map_server's pixel values (negate: 0) and thresholds on the occupancy probability
OCCUPIED = 0
FREE = 254
UNKNOWN = 205
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196


@dataclass(frozen=True)
class OccupancyGrid:
    """An occupancy grid in the world frame (ENU), as ROS ``map_server`` reads it.

    ``image`` ``(H, W)`` uint8: 0 occupied, 254 free, 205 unknown; row 0 is the top of the map
    (largest y), column 0 the left (smallest x). ``resolution_m`` cell edge; ``origin_xy``
    ``(2,)`` world position of the lower-left corner of the lower-left cell. ``log_odds``
    ``(H, W)`` float32 in the same layout (0 where never observed); ``hits`` / ``passes``
    ``(H, W)`` int32 number of scans that hit / crossed each cell.
    """

    image: np.ndarray
    resolution_m: float
    origin_xy: np.ndarray
    log_odds: np.ndarray
    hits: np.ndarray
    passes: np.ndarray
    trajectory: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))

    @property
    def probability(self) -> np.ndarray:
        """``(H, W)`` occupancy probability (0.5 where never observed)."""
        return 1.0 / (1.0 + np.exp(-self.log_odds.astype(np.float64)))

    @property
    def observed(self) -> np.ndarray:
        return (self.hits + self.passes) > 0

    def world_to_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)`` int arrays of world points ``(N, 2)`` (may fall outside the image)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin_xy[0]) / self.resolution_m).astype(np.int64)
        row_up = np.floor((xy[:, 1] - self.origin_xy[1]) / self.resolution_m).astype(np.int64)
        return self.image.shape[0] - 1 - row_up, col

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x of every column ``(W,)`` and y of every row ``(H,)`` (cell centres)."""
        h, w = self.image.shape
        x = self.origin_xy[0] + (np.arange(w) + 0.5) * self.resolution_m
        y = self.origin_xy[1] + (h - 1 - np.arange(h) + 0.5) * self.resolution_m
        return x, y

    def yaml_dict(self, image_name: str) -> dict[str, Any]:
        """The map_server YAML metadata for this grid saved as ``image_name``."""
        return {
            "image": image_name,
            "mode": "trinary",
            "resolution": float(self.resolution_m),
            "origin": [round(float(self.origin_xy[0]), 9), round(float(self.origin_xy[1]), 9), 0.0],
            "negate": 0,
            "occupied_thresh": OCCUPIED_THRESH,
            "free_thresh": FREE_THRESH,
        }


# keyframes per block of the grid's beams: the (k, B) and (k, B, 2) temporaries stay a few MB
GRID_BLOCK = 256


def _frame(flight: Flight, frontend: FrontEnd, poses: np.ndarray, config: MapsConfig) -> dict[str, Any]:
    """The grid's frame: the laser poses and the cells covering them and every return plus the
    margin (``lo`` the lower-left corner, ``w`` × ``h`` cells), the returns taken block by block."""
    poses = _check_poses(frontend, poses)
    res = float(config.grid_resolution_m)
    if res <= 0:
        raise ExportError(f"maps.grid_resolution_m must be positive, got {res}")
    geo = flight.scan.geometry
    T_bl, _ = laser_in_body(flight)
    frame: dict[str, Any] = {
        "poses": poses, "res": res, "free_range": float(config.grid_free_range_m or geo.range_max_m),
        "laser_pose": compose(poses, T_bl),  # (K, 3) laser in world
        "angles": geo.angles_rad, "index": np.asarray(frontend.scan_index, np.int64),
    }
    laser_pose = frame["laser_pose"]
    lo, hi = column_bounds(laser_pose[:, :2])
    for k0 in range(0, len(poses), GRID_BLOCK):
        _, _, hit_xy = _block_beams(flight, frame, k0)
        if hit_xy.size:
            hit_lo, hit_hi = column_bounds(hit_xy)
            lo, hi = np.minimum(lo, hit_lo), np.maximum(hi, hit_hi)
    lo = lo - config.grid_margin_m
    hi = hi + config.grid_margin_m
    w, h = (np.ceil((hi - lo) / res).astype(int) + 1).tolist()
    if w * h > 200_000_000:
        raise ExportError(
            f"occupancy grid of {w}x{h} cells is too large; raise maps.grid_resolution_m "
            f"(now {res} m)"
        )
    frame.update(lo=np.floor(lo / res) * res, w=w, h=h)  # cells aligned on multiples of the resolution
    return frame


def _block_beams(flight: Flight, frame: dict[str, Any], k0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beams of keyframes ``k0 : k0 + GRID_BLOCK``: ``hit`` ``(k, B)`` (a valid return),
    ``reach`` ``(k, B)`` each beam's free extent and ``hit_xy`` ``(n, 2)`` the returns in
    the world, in the order of ``np.nonzero(hit)``."""
    geo = flight.scan.geometry
    res, laser_pose = frame["res"], frame["laser_pose"][k0 : k0 + GRID_BLOCK]
    # this block's scans, then float64 (a copy of these keyframes' ranges only)
    ranges = np.asarray(flight.scan.ranges_m)[frame["index"][k0 : k0 + GRID_BLOCK]].astype(np.float64, copy=False)
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(ranges) & (ranges >= geo.range_min_m) & (ranges < geo.range_max_m)
        no_return = (ranges == np.inf) | (np.isfinite(ranges) & (ranges >= geo.range_max_m))
    # Free-space extent of each beam: to one cell short of the return (a ray grazing the
    # surface cell must not clear it), to the free range, or nothing.
    reach = np.where(hit, np.maximum(ranges - res, 0.0), np.where(no_return, frame["free_range"], 0.0))
    k_idx, b_idx = np.nonzero(hit)
    ang_hit = frame["angles"][b_idx] + laser_pose[k_idx, 2]
    # laser_pose[k_idx, :2] + r_hit[:, None] * (cos, sin)(ang_hit), in one buffer
    hit_xy = np.empty((len(k_idx), 2))
    np.cos(ang_hit, out=hit_xy[:, 0])
    np.sin(ang_hit, out=hit_xy[:, 1])
    del ang_hit
    hit_xy *= ranges[k_idx, b_idx][:, None]
    hit_xy += laser_pose[k_idx, :2]
    return hit, reach, hit_xy


def _hit_cells(hit_xy: np.ndarray, lo: np.ndarray, res: float) -> np.ndarray:
    """``(n, 2)`` int64 col,row (y-up) of the returns ``hit_xy`` (overwritten)."""
    hit_xy -= lo
    hit_xy /= res
    return np.floor(hit_xy, out=hit_xy).astype(np.int64)


def _beams(flight: Flight, frontend: FrontEnd, poses: np.ndarray, config: MapsConfig) -> dict[str, Any]:
    """The grid's frame (:func:`_frame`) with the beams of all keyframes at once: ``hit`` and
    ``reach`` ``(K, B)``, ``hc`` ``(N, 2)`` the returns' cells (what the grid is cast from, for
    comparing with a reference; :func:`occupancy_grid` works block by block)."""
    b = _frame(flight, frontend, poses, config)
    hit, reach, hc = [], [], []
    for k0 in range(0, len(b["poses"]), GRID_BLOCK):
        hit_k, reach_k, hit_xy = _block_beams(flight, b, k0)
        hit.append(hit_k)
        reach.append(reach_k)
        hc.append(_hit_cells(hit_xy, b["lo"], b["res"]))
    n_beams = len(b["angles"])
    b.update(
        hit=np.concatenate(hit) if hit else np.zeros((0, n_beams), bool),
        reach=np.concatenate(reach) if reach else np.zeros((0, n_beams)),
        hc=np.concatenate(hc) if hc else np.zeros((0, 2), np.int64),
    )
    return b


def _end_cells(laser_pose: np.ndarray, angles: np.ndarray, reach: np.ndarray, lo: np.ndarray, res: float) -> np.ndarray:
    """``(K, B, 2)`` col,row of the cell where each beam's free extent ``reach`` ends, in a
    y-up raster (row 0 at the bottom; the grid flips to the image convention at the end):
    ``floor((origin + reach * (cos, sin)(angle) - lo) / res)``, computed in one float buffer
    (the same operations in the same order as with temporaries, so the same cells)."""
    ang = angles[None, :] + laser_pose[:, 2:3]  # (K, B) world beam directions
    ends = np.empty(ang.shape + (2,))
    np.cos(ang, out=ends[..., 0])
    np.sin(ang, out=ends[..., 1])
    del ang
    ends *= reach[..., None]
    ends += laser_pose[:, None, :2]
    ends -= lo
    ends /= res
    np.floor(ends, out=ends)
    return ends.astype(np.int64)


def hit_cell_count(flight: Flight, frontend: FrontEnd, poses: np.ndarray, config: MapsConfig | None = None) -> int:
    """Number of cells of :func:`occupancy_grid` that any scan hits (``count_nonzero(hits)``),
    without casting the rays."""
    b = _frame(flight, frontend, poses, config or MapsConfig())
    hit = np.zeros(b["h"] * b["w"], bool)
    for k0 in range(0, len(b["poses"]), GRID_BLOCK):
        hc = _hit_cells(_block_beams(flight, b, k0)[2], b["lo"], b["res"])
        hit[hc[:, 1] * b["w"] + hc[:, 0]] = True
    return int(np.count_nonzero(hit))


def occupancy_grid(
    flight: Flight,
    frontend: FrontEnd,
    poses: np.ndarray,
    config: MapsConfig | None = None,
    *,
    trajectory: str = "",
) -> OccupancyGrid:
    """The occupancy grid of the keyframes' scans on ``poses`` ``(K, 3)``.

    The grid covers the laser origins and all returns plus ``config.grid_margin_m``, at
    ``config.grid_resolution_m`` per cell. The rays are cast block by block of keyframes
    (each scan's own cells are counted within its block, so the counts are those of one pass).
    """
    config = config or MapsConfig()
    b = _frame(flight, frontend, poses, config)
    res, lo, w, h, laser_pose = b["res"], b["lo"], b["w"], b["h"], b["laser_pose"]
    n_scans = len(b["poses"])
    hits = np.zeros((h, w), np.int32)
    # per cell, side by side: the last scan of the block that crossed or hit it, and the passes
    state = np.zeros((h, w, 2), np.int16 if n_scans < 32767 else np.int32)  # int16: half the memory traffic
    for k0 in range(0, n_scans, GRID_BLOCK):
        hit, reach, hit_xy = _block_beams(flight, b, k0)
        pose_k = laser_pose[k0 : k0 + GRID_BLOCK]
        cells_ends = _end_cells(pose_k, b["angles"], reach, lo, res)
        cells_origin = np.floor((pose_k[:, :2] - lo) / res).astype(np.int64)
        # each (scan, cell) pair counts once, as a hit or else as a pass
        k_idx, _ = np.nonzero(hit)
        hit_bounds = np.searchsorted(k_idx, np.arange(len(pose_k) + 1))  # k_idx is sorted
        state[:, :, 0] = -1
        cast_into(cells_origin, cells_ends, reach > 0, _hit_cells(hit_xy, lo, res), hit_bounds, w, h, hits, state)
    passes = state[:, :, 1].astype(np.int32)
    del state
    return _grid_of_counts(hits, passes, lo, res, config, trajectory)


def _grid_of_counts(
    hits: np.ndarray, passes: np.ndarray, lo: np.ndarray, res: float, config: MapsConfig, trajectory: str
) -> OccupancyGrid:
    """The grid of the y-up ``hits`` and ``passes`` counts: log-odds, probability, image."""
    # clip(hits * l_hit + passes * l_free) in one float64 buffer (the same values)
    lodds64 = hits * config.grid_log_odds_hit
    lodds64 += passes * config.grid_log_odds_free
    np.clip(lodds64, -config.grid_log_odds_clamp, config.grid_log_odds_clamp, out=lodds64)
    lodds = lodds64.astype(np.float32)
    # p = 1 / (1 + exp(-lodds)) in float64, in the same buffer
    p = np.negative(lodds, out=lodds64, dtype=np.float64)
    np.exp(p, out=p)
    p += 1.0
    np.divide(1.0, p, out=p)
    observed = (hits + passes) > 0
    image = np.full(hits.shape, UNKNOWN, np.uint8)
    image[observed & (p > OCCUPIED_THRESH)] = OCCUPIED
    image[observed & (p < FREE_THRESH)] = FREE
    del p, lodds64, observed
    return OccupancyGrid(
        image=np.ascontiguousarray(np.flipud(image)),
        resolution_m=res,
        origin_xy=lo.astype(float),
        log_odds=np.ascontiguousarray(np.flipud(lodds)),
        hits=np.ascontiguousarray(np.flipud(hits)),
        passes=np.ascontiguousarray(np.flipud(passes)),
        trajectory=trajectory,
    )


def grid_counts_reference(
    cells_origin: np.ndarray, cells_ends: np.ndarray, reaches: np.ndarray, hc: np.ndarray,
    hit_bounds: np.ndarray, w: int, h: int,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`mapreview.maps.kernels.cast_rays` with NumPy and OpenCV: the hits by ``unique`` of
    the (scan, cell) pairs; per scan, all its rays in one ``cv2.polylines`` call on a mask of the
    scan's bounding box (kept as the reference the kernel is tested against)."""
    k_idx = np.repeat(np.arange(cells_origin.shape[0]), np.diff(hit_bounds))
    flat = np.unique(k_idx * (h * w) + hc[:, 1] * w + hc[:, 0])
    hits = np.bincount(flat % (h * w), minlength=h * w).astype(np.int32).reshape(h, w)
    passes = np.zeros((h, w), np.int32)
    for k in range(cells_origin.shape[0]):
        ends_k = cells_ends[k][reaches[k]]
        if ends_k.size == 0:
            continue
        box = np.vstack([cells_origin[k : k + 1], ends_k])
        c0, r0 = np.maximum(box.min(0), 0)
        c1, r1 = np.minimum(box.max(0), [w - 1, h - 1])
        if c1 < c0 or r1 < r0:
            continue
        mask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)
        # one straight ray per beam (OpenCV rasterises all of them in one call)
        rays = np.stack([np.broadcast_to(cells_origin[k], ends_k.shape), ends_k], axis=1) - [c0, r0]
        cv2.polylines(mask, rays.astype(np.int32), False, 1)
        own = hc[hit_bounds[k] : hit_bounds[k + 1]] - [c0, r0]
        inside = (own[:, 0] >= 0) & (own[:, 1] >= 0) & (own[:, 0] < mask.shape[1]) & (own[:, 1] < mask.shape[0])
        mask[own[inside, 1], own[inside, 0]] = 0  # a cell hit by this scan is not free in it
        passes[r0 : r1 + 1, c0 : c1 + 1] += mask
    return hits, passes
