"""Every export written from the simulated forest and read back by the library users open it with."""

from __future__ import annotations

import csv
import json
from html.parser import HTMLParser
from pathlib import Path

import cv2
import laspy
import numpy as np
import open3d as o3d
import pytest
import yaml
from synthetic.maps import World, corrupt, make_world, with_poses

from mapreview.config import Config, MapsConfig
from mapreview.errors import ExportError
from mapreview.maps import FORMATS, build_layers, export_maps
from mapreview.maps.geo import local_to_wgs84
from mapreview.maps.occupancy import FREE, OCCUPIED


@pytest.fixture(scope="module")
def world() -> World:
    return make_world(seed=11)


@pytest.fixture(scope="module")
def solutions(world: World):
    fe, front = with_poses(world, corrupt(world.truth_poses, seed=2), "frontend")
    _, glob = with_poses(world, world.truth_poses, "global")
    return fe, {"frontend": front, "global": glob}


@pytest.fixture(scope="module")
def exported(world: World, solutions, tmp_path_factory) -> tuple[Path, list[Path]]:
    fe, sols = solutions
    out = tmp_path_factory.mktemp("export")
    files = export_maps(out, flight=world.flight, frontend=fe, graph=world.graph, solutions=sols, formats="all", config=Config())
    return out, files


@pytest.fixture(scope="module")
def layers(world: World, solutions):
    fe, sols = solutions
    return build_layers(world.flight, fe, world.graph, sols["global"], MapsConfig(), trajectory="global")


def test_all_formats_are_written_with_the_contract_names(exported) -> None:
    out, files = exported
    names = {p.name for p in files}
    contract = {"map.ply", "map.pgm", "map.yaml", "trees.csv", "trajectory_frontend.tum", "trajectory_global.tum"}
    assert contract <= names
    assert {"map.pcd", "map.las", "map.laz", "trees.geojson", "trajectory_global.kitti", "maps.mcap", "report.html"} <= names
    assert all(p.exists() and p.stat().st_size > 0 and p.parent == out for p in files)


@pytest.mark.parametrize("suffix", ["ply", "pcd"])
def test_point_clouds_read_back_with_open3d(exported, layers, suffix: str) -> None:
    out, _ = exported
    pcd = o3d.t.io.read_point_cloud(str(out / f"map.{suffix}"))
    xyz = pcd.point.positions.numpy()
    np.testing.assert_allclose(xyz, layers.cloud.xyz_m, atol=1e-6)
    np.testing.assert_array_equal(pcd.point["keyframe"].numpy().ravel(), layers.cloud.keyframe)
    np.testing.assert_allclose(pcd.point["stamp_s"].numpy().ravel(), layers.cloud.stamp_ns * 1e-9, atol=1e-6)
    legacy = o3d.io.read_point_cloud(str(out / f"map.{suffix}"))  # the classic reader too
    assert len(legacy.points) == len(layers.cloud)


@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_las_and_laz_read_back_with_laspy(exported, layers, suffix: str) -> None:
    out, _ = exported
    las = laspy.read(out / f"map.{suffix}")
    assert las.header.point_count == len(layers.cloud)
    xyz = np.column_stack([las.x, las.y, las.z])
    np.testing.assert_allclose(xyz, layers.cloud.xyz_m, atol=1e-3)
    np.testing.assert_allclose(las.gps_time, layers.cloud.stamp_ns * 1e-9, atol=1e-6)
    np.testing.assert_array_equal(las.keyframe, layers.cloud.keyframe)
    with laspy.open(out / f"map.{suffix}") as f:
        assert f.header.are_points_compressed == (suffix == "laz")


def test_occupancy_reads_back_as_map_server_does(exported, layers) -> None:
    out, _ = exported
    meta = yaml.safe_load((out / "map.yaml").read_text())
    img = cv2.imread(str(out / meta["image"]), cv2.IMREAD_UNCHANGED)
    assert (out / "map.pgm").read_bytes()[:2] == b"P5"
    np.testing.assert_array_equal(img, layers.grid.image)
    assert meta["resolution"] == pytest.approx(0.1) and meta["mode"] == "trinary"
    # a tree's near side, located through the YAML origin alone, is occupied; the path is free
    res, (ox, oy, _) = meta["resolution"], meta["origin"]
    h = img.shape[0]

    def pixel(x: float, y: float) -> int:
        return int(img[h - 1 - int((y - oy) // res), int((x - ox) // res)])

    keyframes = np.loadtxt(out / "trajectory_global.tum")[:, 1:3]
    assert np.mean([pixel(x, y) == FREE for x, y in keyframes]) > 0.95
    assert np.count_nonzero(img == OCCUPIED) > 50


def test_trees_csv(exported, layers) -> None:
    out, _ = exported
    with (out / "trees.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:5] == ["id", "x", "y", "radius", "n_obs"]
    assert len(rows) == len(layers.inventory)
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    np.testing.assert_allclose(xy, layers.inventory.xy_m, atol=1e-4)
    np.testing.assert_array_equal([int(r["n_obs"]) for r in rows], layers.inventory.n_obs)
    np.testing.assert_allclose([float(r["diameter_m"]) for r in rows], 2 * layers.inventory.radius_m, atol=1e-4)


def test_geojson_local_says_so(exported, layers) -> None:
    out, _ = exported
    doc = json.loads((out / "trees.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == len(layers.inventory)
    assert "not WGS84" in doc["properties"]["coordinates"] and doc["crs"]["properties"]["name"] == "LOCAL_MAP_FRAME_METRES"
    xy = np.array([f["geometry"]["coordinates"] for f in doc["features"]])
    np.testing.assert_allclose(xy, layers.inventory.xy_m, atol=1e-9)


def test_geojson_and_csv_georeferenced(world: World, solutions, tmp_path: Path) -> None:
    fe, sols = solutions
    cfg = MapsConfig(geo_origin_lat_lon=[47.3769, 8.5417], geo_heading_deg=90.0)
    export_maps(tmp_path, flight=world.flight, frontend=fe, graph=world.graph, solutions=sols, formats=["geojson", "trees-csv"], config=cfg)
    doc = json.loads((tmp_path / "trees.geojson").read_text())
    assert "crs" not in doc and doc["properties"]["coordinates"].startswith("WGS84")
    lonlat = np.array([f["geometry"]["coordinates"] for f in doc["features"]])
    local = np.array([[f["properties"]["x_local_m"], f["properties"]["y_local_m"]] for f in doc["features"]])
    # ENU-aligned map: +x east, +y north; 1 deg latitude is 111.2 km here, 1 deg longitude 75.4 km
    np.testing.assert_allclose((lonlat[:, 1] - 47.3769) * 111_177, local[:, 1], atol=0.05)
    np.testing.assert_allclose((lonlat[:, 0] - 8.5417) * 75_440, local[:, 0], atol=0.1)
    with (tmp_path / "trees.csv").open() as f:
        rows = list(csv.DictReader(f))
    np.testing.assert_allclose([float(r["lat"]) for r in rows], lonlat[:, 1], atol=1e-8)
    # heading 0: the map's +x points north
    north = local_to_wgs84(np.array([[100.0, 0.0]]), [47.3769, 8.5417], 0.0)[0]
    assert north[1] > 47.3769 and abs(north[0] - 8.5417) < 1e-9
    with pytest.raises(ExportError, match="WGS84"):
        local_to_wgs84(np.zeros((1, 2)), [123.0, 8.0], 0.0)


def test_trajectories_tum_and_kitti(exported, world: World, solutions) -> None:
    out, _ = exported
    _, sols = solutions
    tum = np.loadtxt(out / "trajectory_frontend.tum")
    assert tum.shape == (len(world.graph.stamp_ns), 8)
    np.testing.assert_allclose(tum[:, 0], world.graph.stamp_ns * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tum[:, 1:3], sols["frontend"].poses[:, :2], atol=1e-6)
    yaw = 2 * np.arctan2(tum[:, 6], tum[:, 7])
    np.testing.assert_allclose(np.cos(yaw), np.cos(sols["frontend"].poses[:, 2]), atol=1e-6)
    # the stamps keep nanoseconds exactly in the text
    first = (out / "trajectory_frontend.tum").read_text().split()[0]
    assert first == f"{world.graph.stamp_ns[0] // 10**9}.{world.graph.stamp_ns[0] % 10**9:09d}"
    kitti = np.loadtxt(out / "trajectory_global.kitti").reshape(-1, 3, 4)
    np.testing.assert_allclose(kitti[:, :2, 3], sols["global"].poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(kitti[:, :, :3]), 1.0, atol=1e-6)


def test_mcap_decodes_with_the_ros2_reader(exported, layers, solutions) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out, _ = exported
    _, sols = solutions
    seen = {}
    with (out / "maps.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, _message, msg in reader.iter_decoded_messages():
            seen[channel.topic] = (schema.name, msg)
    assert seen["/mapreview/path/global"][0] == "nav_msgs/msg/Path"
    path = seen["/mapreview/path/global"][1]
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
    np.testing.assert_allclose(xy, sols["global"].poses[:, :2])
    assert "/mapreview/path/frontend" in seen
    name, cloud = seen["/mapreview/map"]
    assert name == "sensor_msgs/msg/PointCloud2" and cloud.header.frame_id == "map"
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "keyframe"]
    pts = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(cloud.width, 4)
    np.testing.assert_allclose(pts[:, :3], layers.cloud.xyz_m)
    name, markers = seen["/mapreview/trees"]
    cylinders = [m for m in markers.markers if m.type == 3]
    assert name == "visualization_msgs/msg/MarkerArray" and len(cylinders) == len(layers.inventory)
    np.testing.assert_allclose([m.scale.x for m in cylinders], 2 * layers.inventory.radius_m)


class _Report(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.sections: list[str] = []
        self.images: list[str] = []
        self.links: list[str] = []
        self.cells: list[str] = []
        self._in_td = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a.get("id", ""))
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag in ("link", "script") and (a.get("href") or a.get("src")):
            self.links.append(a.get("href") or a.get("src"))
        self._in_td = tag == "td"

    def handle_data(self, data):
        if self._in_td:
            self.cells.append(data)


def test_html_report_is_self_contained(exported) -> None:
    out, _ = exported
    parser = _Report()
    parser.feed((out / "report.html").read_text(encoding="utf-8"))
    assert parser.sections == ["maps", "quality", "truth", "trees", "loops", "validation"]
    assert len(parser.images) == 2 and all(s.startswith("data:image/png;base64,") for s in parser.images)
    assert parser.links == []  # nothing to fetch
    import base64

    png = base64.b64decode(parser.images[1].split(",", 1)[1])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] > 400
    assert "accepted" in parser.cells  # the loop closure's status


def test_unknown_format_names_the_known_ones(world: World, solutions, tmp_path: Path) -> None:
    fe, sols = solutions
    with pytest.raises(ExportError, match="unknown export format.*shp.*known: ply, pcd"):
        export_maps(tmp_path, flight=world.flight, frontend=fe, graph=world.graph, solutions=sols, formats=["ply", "shp"], config=None)
    with pytest.raises(ExportError, match="no 'reviewed' trajectory"):
        export_maps(tmp_path, flight=world.flight, frontend=fe, graph=world.graph, solutions=sols, formats=["ply"], trajectory="reviewed")
    assert "g2o" in FORMATS


def test_g2o_is_delegated_to_the_backend(world: World, solutions, tmp_path: Path) -> None:
    pytest.importorskip("mapreview.backend.g2o")
    fe, sols = solutions
    files = export_maps(tmp_path, flight=world.flight, frontend=fe, graph=world.graph, solutions=sols, formats="g2o")
    text = files[0].read_text()
    assert files[0].name == "graph.g2o"
    assert text.count("VERTEX_SE2") == len(world.graph.stamp_ns)


def test_a_flight_without_returns_exports_what_exists(world: World, solutions, tmp_path: Path) -> None:
    from dataclasses import replace

    fe, sols = solutions
    empty_scan = replace(world.flight.scan, ranges_m=np.full_like(world.flight.scan.ranges_m, np.inf))
    flight = replace(world.flight, scan=empty_scan)
    files = export_maps(tmp_path, flight=flight, frontend=fe, graph=world.graph, solutions=sols, formats=["pgm", "trees-csv", "html"])
    assert {p.name for p in files} == {"map.pgm", "map.yaml", "trees.csv", "report.html"}
    img = cv2.imread(str(tmp_path / "map.pgm"), cv2.IMREAD_UNCHANGED)
    assert not (img == OCCUPIED).any() and (img == FREE).any()  # no return: free space only
    with pytest.raises(ExportError, match="no points"):
        export_maps(tmp_path, flight=flight, frontend=fe, graph=world.graph, solutions=sols, formats=["las"])
