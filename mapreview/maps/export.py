"""Exporters: the files other tools open, and :func:`export_maps`, the one entry point.

=========== ==================================== =============================================
format      file(s)                              opened by
=========== ==================================== =============================================
ply         ``map.ply``                          Open3D, CloudCompare, MeshLab
pcd         ``map.pcd``                          PCL, Open3D
las / laz   ``map.las`` / ``map.laz``            CloudCompare, lidR, PDAL (laspy writes them)
pgm         ``map.pgm`` + ``map.yaml``           ROS ``map_server`` / ``nav2_map_server``
trees-csv   ``trees.csv``                        spreadsheets, R, pandas
geojson     ``trees.geojson``                    QGIS, geojson.io (WGS84 when geo-referenced)
tum         ``trajectory_<kind>.tum``            evo (``evo_ape tum``)
kitti       ``trajectory_<kind>.kitti``          evo (``evo_ape kitti``)
g2o         ``graph.g2o``                        g2o, GTSAM (written by the back-end)
mcap        ``maps.mcap``                        Foxglove (ROS 2 CDR)
html        ``report.html``                      any browser (self-contained)
=========== ==================================== =============================================

Point clouds carry per point ``stamp_s`` (seconds of the log's clock; LAS ``gps_time``) and the
source ``keyframe``; z is the flight height. Everything is in the map frame (world, ENU).
"""

from __future__ import annotations

import csv
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

if TYPE_CHECKING:
    import open3d as o3d

from mapreview.atomicio import atomic_path
from mapreview.atomicio import write_text as _write_text
from mapreview.backend.g2o import write_g2o
from mapreview.config import Config, MapsConfig
from mapreview.errors import ExportError
from mapreview.geometry import quat_from_yaw
from mapreview.lazy import import_open3d
from mapreview.maps.build import MapLayers, build_layers
from mapreview.maps.geo import local_to_wgs84
from mapreview.maps.mcap_export import write_mcap
from mapreview.maps.occupancy import OccupancyGrid
from mapreview.maps.report import render_report
from mapreview.types import Flight, FrontEnd, MapCloud, PoseGraph, Solution, TreeInventory

log = logging.getLogger(__name__)

FORMATS = ("ply", "pcd", "las", "laz", "pgm", "trees-csv", "geojson", "tum", "kitti", "g2o", "mcap", "html")


def resolve_formats(formats: Sequence[str] | str) -> list[str]:
    """Known format names in :data:`FORMATS` order; ``"all"`` means every one."""
    names = [formats] if isinstance(formats, str) else list(formats)
    names = [n.strip().lower() for n in names if n and n.strip()]
    if not names:
        raise ExportError(f"no export format given; choose from {', '.join(FORMATS)} or all")
    if "all" in names:
        return list(FORMATS)
    unknown = [n for n in names if n not in FORMATS]
    if unknown:
        raise ExportError(f"unknown export format(s) {', '.join(unknown)}; known: {', '.join(FORMATS)}, all")
    return [f for f in FORMATS if f in names]


def _maps_config(config: Config | MapsConfig | None) -> MapsConfig:
    if config is None:
        return MapsConfig()
    return config.maps if isinstance(config, Config) else config


def _prepare(path: str | Path) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{path.parent}: cannot create the output folder ({exc.strerror}) — choose another --out") from exc
    return path


def writable_dir(path: str | Path) -> Path:
    """``path`` as an output folder that exists and takes files, checked before any work: made
    if missing, then a probe file written and removed. ExportError names the folder otherwise
    (an existing file, a folder below a file, the kernel's virtual file systems, no permission)."""
    path = Path(path)
    remedy = "choose another --out folder"
    if path.exists() and not path.is_dir():
        raise ExportError(f"{path}: exists and is not a folder — {remedy}")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{path}: cannot create the output folder ({exc.strerror or exc}) — {remedy}") from None
    probe = path / f".mapreview-probe-{os.getpid()}"
    try:
        with open(probe, "xb") as fh:
            fh.write(b"probe\n")
        probe.unlink()
    except OSError as exc:
        raise ExportError(f"{path}: cannot write files in the output folder ({exc.strerror or exc}) — {remedy}") from None
    return path


def _stamp_s(cloud: MapCloud) -> np.ndarray:
    return cloud.stamp_ns.astype(np.float64) * 1e-9


# --------------------------------------------------------------------------------------------
# point clouds
def _tensor_cloud(cloud: MapCloud) -> o3d.t.geometry.PointCloud:
    o3d = import_open3d()

    cpu = o3d.core.Device("CPU:0")
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(cloud.xyz_m, np.float32), o3d.core.float32, cpu))
    pcd.point["stamp_s"] = o3d.core.Tensor(_stamp_s(cloud).reshape(-1, 1), o3d.core.float64, cpu)
    pcd.point["keyframe"] = o3d.core.Tensor(cloud.keyframe.astype(np.int32).reshape(-1, 1), o3d.core.int32, cpu)
    return pcd


def write_point_cloud(cloud: MapCloud, path: str | Path) -> Path:
    """PLY or PCD (by suffix, binary) with Open3D, with ``stamp_s`` and ``keyframe`` fields."""
    o3d = import_open3d()

    path = _prepare(path)
    if len(cloud) == 0:
        raise ExportError(f"{path}: the map has no points — the scans have no valid returns")
    with atomic_path(path) as tmp:
        if not o3d.t.io.write_point_cloud(tmp, _tensor_cloud(cloud)):
            raise ExportError(f"{path}: Open3D could not write the point cloud")
    return path


def write_las(cloud: MapCloud, path: str | Path) -> Path:
    """LAS 1.4 point format 1 (``.las``) or its LAZ compression (``.laz``, lazrs) with laspy.

    ``gps_time`` holds seconds of the log's clock, an extra dimension ``keyframe`` the source
    keyframe; coordinates in the map frame at millimetre resolution.
    """
    import laspy

    path = _prepare(path)
    if len(cloud) == 0:
        raise ExportError(f"{path}: the map has no points — the scans have no valid returns")
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="keyframe", type=np.uint32, description="source keyframe"))
    xyz = cloud.xyz_m.astype(np.float64)
    header.offsets = np.floor(xyz.min(0))
    header.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.gps_time = _stamp_s(cloud)
    las.keyframe = cloud.keyframe.astype(np.uint32)
    try:
        with atomic_path(path) as tmp:
            if path.suffix.lower() == ".laz":
                las.write(str(tmp), laz_backend=laspy.LazBackend.Lazrs)
            else:
                las.write(str(tmp))
    except (OSError, laspy.LaspyException) as exc:
        raise ExportError(f"{path}: cannot write LAS/LAZ ({exc})") from exc
    return path


# --------------------------------------------------------------------------------------------
# occupancy grid
def write_occupancy(grid: OccupancyGrid, pgm_path: str | Path) -> tuple[Path, Path]:
    """``map.pgm`` (binary P5 written by OpenCV) and ``map.yaml`` beside it (map_server)."""
    import cv2

    pgm_path = _prepare(pgm_path)
    with atomic_path(pgm_path) as tmp:
        if not cv2.imwrite(str(tmp), grid.image):
            raise ExportError(f"{pgm_path}: OpenCV could not write the PGM image")
    yaml_path = pgm_path.with_suffix(".yaml")
    _write_text(yaml_path, yaml.safe_dump(grid.yaml_dict(pgm_path.name), sort_keys=False))
    return pgm_path, yaml_path


# --------------------------------------------------------------------------------------------
# trees
TREE_COLUMNS = ["id", "x", "y", "radius", "n_obs", "diameter_m", "radius_std_m", "x_std_m", "y_std_m", "contour_spread_m", "landmarks"]


def _tree_rows(inventory: TreeInventory) -> list[list[float | str]]:
    rows: list[list[float | str]] = []
    for i in range(len(inventory)):
        cov = inventory.xy_cov[i]
        # the graph's landmarks merged into this stem, space-separated (one stem, two passes)
        ids = inventory.landmark_ids[i] if inventory.landmark_ids else [i]
        rows.append([
            i, inventory.xy_m[i, 0], inventory.xy_m[i, 1], inventory.radius_m[i], int(inventory.n_obs[i]),
            2 * inventory.radius_m[i], inventory.radius_std_m[i], np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1]),
            inventory.contour_spread_m[i], " ".join(str(int(v)) for v in ids),
        ])
    return rows


def _num(v: object) -> object:
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{float(v):.4f}"
    return v


def write_trees_csv(inventory: TreeInventory, path: str | Path, config: MapsConfig | None = None) -> Path:
    """``trees.csv``: ``id,x,y,radius,n_obs`` (metres, map frame) then diameter, uncertainties,
    contour spread and ``landmarks`` (the graph's landmark ids merged into the stem); with a geo-reference also ``lat,lon`` (WGS84 degrees). Empty cells are
    unknown values."""
    config = config or MapsConfig()
    path = _prepare(path)
    geo = config.geo_origin_lat_lon is not None
    lonlat = local_to_wgs84(inventory.xy_m, config.geo_origin_lat_lon, config.geo_heading_deg) if geo and len(inventory) else None
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TREE_COLUMNS + (["lat", "lon"] if geo else []))
        for i, row in enumerate(_tree_rows(inventory)):
            extra = [f"{lonlat[i, 1]:.8f}", f"{lonlat[i, 0]:.8f}"] if lonlat is not None else []
            w.writerow([_num(v) for v in row] + extra)
    return path


def write_trees_geojson(
    inventory: TreeInventory, path: str | Path, config: MapsConfig | None = None, *, trajectory: str = ""
) -> Path:
    """``trees.geojson``: a FeatureCollection of Point features, one per tree.

    With ``config.geo_origin_lat_lon`` the coordinates are WGS84 longitude/latitude (RFC 7946);
    without, they are local map-frame metres, which the collection states in its ``crs`` member
    and in ``properties.coordinates`` so no GIS mistakes them for degrees.
    """
    config = config or MapsConfig()
    path = _prepare(path)
    geo = config.geo_origin_lat_lon is not None
    coords = local_to_wgs84(inventory.xy_m, config.geo_origin_lat_lon, config.geo_heading_deg) if geo and len(inventory) else inventory.xy_m
    features = []
    for i, row in enumerate(_tree_rows(inventory)):
        values = {k: (None if isinstance(v, float) and not np.isfinite(v) else (float(v) if isinstance(v, (float, np.floating)) else int(v))) for k, v in zip(TREE_COLUMNS[:-1], row[:-1], strict=True)}
        diameter = values["diameter_m"]
        props: dict[str, float | list[int] | None] = {
            **values, "landmarks": [int(v) for v in str(row[-1]).split()],
            "diameter_cm": None if diameter is None else round(100 * diameter, 1),
        }
        if geo:
            props["x_local_m"], props["y_local_m"] = float(inventory.xy_m[i, 0]), float(inventory.xy_m[i, 1])
        features.append({
            "type": "Feature", "id": i,
            "geometry": {"type": "Point", "coordinates": [float(coords[i, 0]), float(coords[i, 1])]},
            "properties": props,
        })
    doc: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    if config.geo_origin_lat_lon is not None:
        doc["properties"] = {
            "coordinates": "WGS84 longitude, latitude (degrees)",
            "geo_origin_lat_lon": [float(v) for v in config.geo_origin_lat_lon],
            "geo_heading_deg": float(config.geo_heading_deg), "trajectory": trajectory,
        }
    else:
        doc["crs"] = {"type": "name", "properties": {"name": "LOCAL_MAP_FRAME_METRES"}}
        doc["properties"] = {
            "coordinates": "local map frame in metres (x, y), ENU, origin at the flight's map origin; not WGS84 — "
            "set maps.geo_origin_lat_lon and maps.geo_heading_deg to geo-reference",
            "trajectory": trajectory,
        }
    _write_text(path, json.dumps(doc, indent=1))
    return path


# --------------------------------------------------------------------------------------------
# trajectories
def write_tum(path: str | Path, stamp_ns: np.ndarray, poses: np.ndarray, z_m: np.ndarray) -> Path:
    """TUM lines ``t x y z qx qy qz qw``, ``t`` in seconds of the log's clock, one per keyframe."""
    path = _prepare(path)
    q = quat_from_yaw(np.asarray(poses)[:, 2])
    with atomic_path(path) as tmp, tmp.open("w") as f:
        for s, p, z, qq in zip(np.asarray(stamp_ns, np.int64), poses, z_m, q, strict=True):
            sec, ns = divmod(int(s), 1_000_000_000)
            f.write(f"{sec}.{ns:09d} {p[0]:.6f} {p[1]:.6f} {z:.6f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}\n")
    return path


def write_kitti(path: str | Path, poses: np.ndarray, z_m: np.ndarray) -> Path:
    """KITTI odometry lines: the 3x4 matrix ``[R | t]`` of ``T_world_body`` row-major, one per
    keyframe (no time column: KITTI's format has none; the TUM file carries the stamps)."""
    path = _prepare(path)
    with atomic_path(path) as tmp, tmp.open("w") as f:
        for p, z in zip(np.asarray(poses, float), z_m, strict=True):
            c, s = np.cos(p[2]), np.sin(p[2])
            m = [c, -s, 0.0, p[0], s, c, 0.0, p[1], 0.0, 0.0, 1.0, z]
            f.write(" ".join(f"{v:.9e}" for v in m) + "\n")
    return path


def _write_g2o(path: Path, graph: PoseGraph, solution: Solution) -> Path:
    with atomic_path(path) as tmp:
        write_g2o(tmp, graph, solution)
    return path


# --------------------------------------------------------------------------------------------
def _value(v: object) -> str:
    return str(getattr(v, "value", v))


def loop_rows_from_graph(graph: PoseGraph, solution: Solution | None = None) -> list[dict[str, Any]]:
    """The loop-closure table rows (``loop_closures.csv``'s columns) from a graph and solution."""
    rows = []
    for c, loop in enumerate(graph.loops):
        rows.append({
            "id": loop.id, "from_t": loop.stamp_i_ns / 1e9, "to_t": loop.stamp_j_ns / 1e9,  # / (not * 1e-9): the double nearest the stamp, written as 1700000053.8
            "dx": float(loop.rel_pose[0]), "dy": float(loop.rel_pose[1]), "dyaw": float(loop.rel_pose[2]),
            "inliers": int(loop.inliers), "rmse": float(loop.rmse_m),
            "gnc_weight": float(solution.loop_weight[c]) if solution is not None and c < len(solution.loop_weight) else float("nan"),
            "status": _value(solution.loop_status[c]) if solution is not None and c < len(solution.loop_status) else "",
        })
    return rows


def export_maps(
    out_dir: str | Path,
    *,
    flight: Flight,
    frontend: FrontEnd,
    graph: PoseGraph,
    solutions: Mapping[str, Solution],
    formats: Sequence[str] | str,
    config: Config | MapsConfig | None = None,
    loop_rows: Sequence[Mapping[str, object]] | None = None,
    trajectory: str = "global",
    layers: Mapping[str, MapLayers] | None = None,
) -> list[Path]:
    """Write ``formats`` (names of :data:`FORMATS`, or ``"all"``) into ``out_dir``.

    The map, trees, grid and MCAP use ``solutions[trajectory]``; TUM/KITTI files are written
    for every solution (``trajectory_<kind>.tum``); the HTML report shows every solution's map
    side by side. ``layers`` may pass :func:`build_layers` results already computed (by kind).
    Returns the written paths.
    """
    fmts = resolve_formats(formats)
    cfg = _maps_config(config)
    if trajectory not in solutions:
        raise ExportError(f"no {trajectory!r} trajectory to export; available: {', '.join(solutions) or 'none'}")
    out = Path(out_dir)
    _prepare(out / "x")
    cache: dict[str, MapLayers] = dict(layers or {})

    def layer(kind: str) -> MapLayers:
        if kind not in cache:
            cache[kind] = build_layers(flight, frontend, graph, solutions[kind], cfg, trajectory=kind)
        return cache[kind]

    sol = solutions[trajectory]
    written: list[Path] = []
    for fmt in fmts:
        if fmt in ("ply", "pcd", "las", "laz"):
            writer = write_las if fmt in ("las", "laz") else write_point_cloud
            written.append(writer(layer(trajectory).cloud, out / f"map.{fmt}"))
        elif fmt == "pgm":
            grid = layer(trajectory).grid
            assert grid is not None  # build_layers makes the grid by default
            written.extend(write_occupancy(grid, out / "map.pgm"))
        elif fmt == "trees-csv":
            written.append(write_trees_csv(layer(trajectory).inventory, out / "trees.csv", cfg))
        elif fmt == "geojson":
            written.append(write_trees_geojson(layer(trajectory).inventory, out / "trees.geojson", cfg, trajectory=trajectory))
        elif fmt == "tum":
            written.extend(write_tum(out / f"trajectory_{k}.tum", graph.stamp_ns, s.poses, graph.z_m) for k, s in solutions.items())
        elif fmt == "kitti":
            written.extend(write_kitti(out / f"trajectory_{k}.kitti", s.poses, graph.z_m) for k, s in solutions.items())
        elif fmt == "g2o":
            written.append(_write_g2o(out / "graph.g2o", graph, sol))
        elif fmt == "mcap":
            lay = layer(trajectory)
            trajs = {k: (graph.stamp_ns, s.poses, graph.z_m) for k, s in solutions.items()}
            height = float(np.median(graph.z_m)) if len(graph.z_m) else 0.0
            with atomic_path(out / "maps.mcap") as tmp:
                write_mcap(tmp, trajectories=trajs, cloud=lay.cloud, inventory=lay.inventory, start_ns=flight.start_ns, flight_height_m=height)
            written.append(out / "maps.mcap")
        elif fmt == "html":
            maps = {k: (layer(k).raw, s.poses, layer(k).inventory) for k, s in solutions.items()}
            text = render_report(
                flight=flight, maps=maps,
                quality={k: layer(k).quality for k in solutions},
                truth={k: layer(k).truth for k in solutions},
                inventory=layer(trajectory).inventory, tree_trajectory=trajectory,
                loop_rows=loop_rows if loop_rows is not None else loop_rows_from_graph(graph, sol),
            )
            written.append(_write_text(out / "report.html", text))
    log.info("exported %d file(s) to %s", len(written), out)
    return written
