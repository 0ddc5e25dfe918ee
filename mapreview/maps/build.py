"""All map products of one trajectory: the web app's layers and the exporters' inputs.

The products the quality figures need (the raw cloud, the tree inventory, the cells hit) are
computed at once; the cleaned cloud and the ray-cast occupancy grid only when first asked for
(the exported trajectory's map, the app's drawing), and then kept, so each product is made at
most once per trajectory. The tree gates and contour spreads find their points on a grid of
buckets (:mod:`mapreview.maps.neighbours`), the revisit distance on a KD-tree of the raw cloud.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from mapreview.config import MapsConfig
from mapreview.maps.metrics import map_kdtree, map_quality, truth_errors
from mapreview.maps.occupancy import OccupancyGrid, hit_cell_count, occupancy_grid
from mapreview.maps.project import clean_cloud, project_scans
from mapreview.maps.trees import tree_inventory
from mapreview.types import Flight, FrontEnd, MapCloud, PoseGraph, Solution, TreeInventory

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    """The threads the lazy products are prefetched on (OpenCV and Open3D work outside the GIL)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapreview-maps")
        return _POOL


class MapLayers:
    """The maps of one trajectory.

    ``raw`` every valid return projected (the quality figures are computed on it, so maps of
    different trajectories compare like for like); ``cloud`` downsampled and outlier-filtered
    (what is exported and drawn); ``inventory`` refitted to ``raw``; ``grid`` the occupancy
    grid (None when built ``with_grid=False``); ``quality`` :func:`map_quality`; ``truth``
    :func:`truth_errors` (``{}`` without truth).

    ``cloud`` and ``grid`` are computed on first access, or on threads after :meth:`prefetch`
    (for the trajectory that will be exported). A pickled ``MapLayers`` keeps what was
    computed; the grid of one that was not needs :meth:`attach` (the flight it came from).
    """

    def __init__(
        self,
        trajectory: str,
        raw: MapCloud,
        inventory: TreeInventory,
        quality: dict[str, Any],
        truth: dict[str, Any],
        *,
        config: MapsConfig,
        cloud: MapCloud | None = None,
        grid: OccupancyGrid | None = None,
        with_grid: bool = True,
        source: tuple[Flight, FrontEnd, np.ndarray] | None = None,
    ) -> None:
        self.trajectory = trajectory
        self.raw = raw
        self.inventory = inventory
        self.quality = quality
        self.truth = truth
        self.config = config
        self.with_grid = with_grid
        self._cloud = cloud
        self._grid = grid
        self._source = source
        self._pending: dict[str, Future[Any]] = {}

    def __getstate__(self) -> dict[str, Any]:
        self._settle(wait=False)  # what is still being computed is cached later
        state = dict(self.__dict__)
        state["_source"] = None  # the flight is cached on its own
        state["_pending"] = {}
        return state

    def prefetch(self) -> MapLayers:
        """Start computing the cleaned cloud and the grid on worker threads; the properties
        then wait for them. Returns ``self``."""
        if self._cloud is None and "cloud" not in self._pending:
            self._pending["cloud"] = _pool().submit(clean_cloud, self.raw, self.config)
        if self._grid is None and self.with_grid and self._source is not None and "grid" not in self._pending:
            flight, frontend, poses = self._source
            self._pending["grid"] = _pool().submit(occupancy_grid, flight, frontend, poses, self.config, trajectory=self.trajectory)
        return self

    def _settle(self, wait: bool = True) -> None:
        """Take the prefetched products that are ready (all of them with ``wait``)."""
        for name in list(self._pending):
            fut = self._pending.get(name)
            if fut is not None and (wait or fut.done()):
                setattr(self, f"_{name}", fut.result())
                self._pending.pop(name, None)

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_pending", {})

    def attach(self, flight: Flight, frontend: FrontEnd, poses: np.ndarray) -> None:
        """Give an unpickled ``MapLayers`` the scans its grid is cast from."""
        self._source = (flight, frontend, np.asarray(poses, float))

    @property
    def computed(self) -> frozenset[str]:
        """The lazy products already computed ("cloud", "grid")."""
        self._settle(wait=False)
        return frozenset(k for k, v in (("cloud", self._cloud), ("grid", self._grid)) if v is not None)

    @property
    def cloud(self) -> MapCloud:
        self._settle()
        if self._cloud is None:
            self._cloud = clean_cloud(self.raw, self.config)
        return self._cloud

    @property
    def grid(self) -> OccupancyGrid | None:
        self._settle()
        if self._grid is None and self.with_grid:
            if self._source is None:
                raise RuntimeError("MapLayers.grid of unpickled layers needs attach(flight, frontend, poses) first")
            flight, frontend, poses = self._source
            self._grid = occupancy_grid(flight, frontend, poses, self.config, trajectory=self.trajectory)
        return self._grid


def build_layers(
    flight: Flight,
    frontend: FrontEnd,
    graph: PoseGraph,
    solution: Solution,
    config: MapsConfig | None = None,
    *,
    trajectory: str | None = None,
    with_grid: bool = True,
) -> MapLayers:
    """Project, inventory and assess the map on ``solution``'s poses; clean and rasterise it
    when asked (see :class:`MapLayers`)."""
    config = config or MapsConfig()
    kind = trajectory or solution.kind
    raw = project_scans(flight, frontend, solution.poses, trajectory=kind, config=config)
    tree = map_kdtree(raw)
    inventory = tree_inventory(graph, solution, raw, config=config)
    hits = hit_cell_count(flight, frontend, solution.poses, config) if with_grid else None
    return MapLayers(
        trajectory=kind,
        raw=raw,
        inventory=inventory,
        quality=map_quality(raw, inventory, hit_cells=hits, config=config, kdtree=tree),
        truth=truth_errors(flight, frontend, graph, solution, inventory=inventory),
        config=config,
        with_grid=with_grid,
        source=(flight, frontend, np.asarray(solution.poses, float)),
    )
