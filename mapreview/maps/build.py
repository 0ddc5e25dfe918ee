"""All map products of one trajectory at once: the web app's layers and the exporters' inputs."""

from __future__ import annotations

from dataclasses import dataclass

from mapreview.config import MapsConfig
from mapreview.maps.metrics import map_quality, truth_errors
from mapreview.maps.occupancy import OccupancyGrid, occupancy_grid
from mapreview.maps.project import clean_cloud, project_scans
from mapreview.maps.trees import tree_inventory
from mapreview.types import Flight, FrontEnd, MapCloud, PoseGraph, Solution, TreeInventory


@dataclass(frozen=True)
class MapLayers:
    """The maps of one trajectory.

    ``raw`` every valid return projected (the quality figures are computed on it, so maps of
    different trajectories compare like for like); ``cloud`` downsampled and outlier-filtered
    (what is exported and drawn); ``inventory`` refitted to ``raw``; ``grid`` the occupancy
    grid; ``quality`` :func:`map_quality`; ``truth`` :func:`truth_errors` (``{}`` without truth).
    """

    trajectory: str
    raw: MapCloud
    cloud: MapCloud
    inventory: TreeInventory
    grid: OccupancyGrid | None
    quality: dict
    truth: dict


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
    """Project, clean, inventory, rasterise and assess the map on ``solution``'s poses."""
    config = config or MapsConfig()
    kind = trajectory or solution.kind
    raw = project_scans(flight, frontend, solution.poses, trajectory=kind, config=config)
    inventory = tree_inventory(graph, solution, raw, config=config)
    grid = occupancy_grid(flight, frontend, solution.poses, config, trajectory=kind) if with_grid else None
    return MapLayers(
        trajectory=kind,
        raw=raw,
        cloud=clean_cloud(raw, config),
        inventory=inventory,
        grid=grid,
        quality=map_quality(raw, inventory, grid=grid, config=config),
        truth=truth_errors(flight, frontend, graph, solution, inventory=inventory),
    )
