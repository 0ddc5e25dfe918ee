"""mapreview.maps — scans projected on a trajectory, tree inventory, quality figures, exports.

Open3D, laspy, mcap and the report template are imported only by the steps that need them.
"""

from mapreview.maps.build import MapLayers, build_layers
from mapreview.maps.export import FORMATS, export_maps, resolve_formats
from mapreview.maps.metrics import map_quality, truth_errors
from mapreview.maps.occupancy import OccupancyGrid, occupancy_grid
from mapreview.maps.project import clean_cloud, downsample, project_scans, remove_outliers
from mapreview.maps.trees import support_points, tree_inventory

__all__ = [
    "FORMATS",
    "MapLayers",
    "OccupancyGrid",
    "build_layers",
    "clean_cloud",
    "downsample",
    "export_maps",
    "map_quality",
    "occupancy_grid",
    "project_scans",
    "remove_outliers",
    "resolve_formats",
    "support_points",
    "tree_inventory",
    "truth_errors",
]
