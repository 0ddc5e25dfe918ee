"""Every export from a real recorded log (datmo_parallel.bag, indoor, motion-capture truth),
read back with the library users open it with."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import laspy
import numpy as np
import open3d as o3d
import pytest
import yaml

from mapreview.config import Config
from mapreview.maps import FORMATS, export_maps


@pytest.fixture(scope="module")
def exported(real_data: Path, tmp_path_factory):
    from mapreview.backend import build_graph
    from mapreview.backend.solver import frontend_solution
    from mapreview.frontend import run_frontend
    from mapreview.logs import open_flight

    config = Config()
    flight = open_flight([real_data / "datmo_parallel.bag"], config.logs)
    fe = run_frontend(flight, config.frontend)
    graph = build_graph(fe, config.backend)
    out = tmp_path_factory.mktemp("real")
    sols = {"frontend": frontend_solution(graph)}
    files = export_maps(out, flight=flight, frontend=fe, graph=graph, solutions=sols, formats="all", config=config, trajectory="frontend")
    return flight, fe, graph, out, files


def test_every_format_from_a_real_log_reads_back(exported) -> None:
    flight, fe, graph, out, files = exported
    names = {p.name for p in files}
    assert {"map.ply", "map.pcd", "map.las", "map.laz", "map.pgm", "map.yaml", "trees.csv", "trees.geojson",
            "trajectory_frontend.tum", "trajectory_frontend.kitti", "maps.mcap", "report.html"} <= names
    assert len(FORMATS) == 12

    n = len(o3d.io.read_point_cloud(str(out / "map.ply")).points)
    assert n > 1000
    assert len(o3d.t.io.read_point_cloud(str(out / "map.pcd")).point.positions) == n
    for suffix in ("las", "laz"):
        las = laspy.read(out / f"map.{suffix}")
        assert las.header.point_count == n
        # the points' times lie within the log
        assert flight.start_ns * 1e-9 - 1e-3 <= las.gps_time.min() <= las.gps_time.max() <= flight.end_ns * 1e-9 + 1e-3

    meta = yaml.safe_load((out / "map.yaml").read_text())
    img = cv2.imread(str(out / meta["image"]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and (img == 0).any() and (img == 254).any()

    with (out / "trees.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == graph.landmark_xy.shape[0]
    doc = json.loads((out / "trees.geojson").read_text())
    assert len(doc["features"]) == len(rows)

    tum = np.loadtxt(out / "trajectory_frontend.tum", ndmin=2)
    assert tum.shape == (len(fe), 8)
    np.testing.assert_allclose(tum[:, 0], fe.stamp_ns * 1e-9, atol=1e-6)
    assert np.loadtxt(out / "trajectory_frontend.kitti", ndmin=2).shape == (len(fe), 12)

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with (out / "maps.mcap").open("rb") as f:
        topics = {ch.topic: msg for _, ch, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()}
    assert topics["/mapreview/map"].width == n
    assert len(topics["/mapreview/path/frontend"].poses) == len(fe)

    text = (out / "report.html").read_text(encoding="utf-8")
    assert "datmo_parallel.bag" in text and text.count("data:image/png;base64,") == 1


@pytest.mark.slow
def test_export_review_of_a_processed_real_log(real_data: Path, tmp_path: Path) -> None:
    from mapreview.cli import main

    out = tmp_path / "proc"
    assert main(["process", str(real_data / "datmo_parallel.bag"), "--out", str(out)]) == 0
    assert main(["export", str(out), "--format", "tum", "trees-csv", "--out", str(out / "exp")]) == 0
    reviewed = np.loadtxt(out / "exp" / "trajectory_reviewed.tum", ndmin=2)
    contract = np.loadtxt(out / "trajectory_global.tum", ndmin=2)
    # no review database yet: the reviewed trajectory is the global one of `process`
    np.testing.assert_allclose(reviewed, contract, atol=1e-6)
    assert (out / "exp" / "trees.csv").read_text().startswith("id,x,y,radius,n_obs")
    # a folder that is not a processed flight is a clear error (exit code 1)
    assert main(["export", str(tmp_path), "--format", "ply"]) == 1
