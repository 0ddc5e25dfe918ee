"""Scan-verified loops on a real indoor log (the first 200 scans of the Intel Research Lab's
CARMEN log, which revisit the lab's rooms and corridors): the global solution beats the
front-end against the log's corrected poses and its drift stays within the goal of 1 % of
distance; the classifier of the scan loops is GNC there, DCS stays for the forest logs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mapreview import geometry as geo
from mapreview.backend import build_graph
from mapreview.backend.solver import GlobalSolver
from mapreview.config import BackendConfig, Config
from mapreview.frontend import run_frontend
from mapreview.logs import open_flight
from mapreview.maps.metrics import truth_at
from mapreview.pipeline import loop_scans, solver_config

INTEL = "intel-corrected.log.gz"
N_SCANS = 200


@pytest.fixture(scope="module")
def intel_head(real_data: Path):
    p = real_data / "carmen" / INTEL
    if not p.is_file():
        pytest.skip(f"{p} absent")
    flight = open_flight(p)
    s = flight.scan
    head = dataclasses.replace(s, stamp_ns=s.stamp_ns[:N_SCANS], ranges_m=s.ranges_m[:N_SCANS],
                               intensities=None if s.intensities is None else s.intensities[:N_SCANS])
    return dataclasses.replace(flight, scan=head)


def test_solver_config_picks_the_scan_loop_classifier(intel_head) -> None:
    cfg = Config()
    fe = run_frontend(dataclasses.replace(intel_head, scan=dataclasses.replace(
        intel_head.scan, stamp_ns=intel_head.scan.stamp_ns[:5], ranges_m=intel_head.scan.ranges_m[:5])), cfg.frontend)
    assert solver_config(fe, cfg).robust == "gnc"  # auto: a room log without trees
    assert solver_config(fe, Config(backend=BackendConfig(scan_loops="off"))).robust == "dcs"
    assert solver_config(fe, Config(backend=BackendConfig(scan_loop_robust="same"))).robust == "dcs"


def test_intel_scan_loops_beat_the_frontend(intel_head) -> None:
    cfg = Config()
    fe = run_frontend(intel_head, cfg.frontend)
    ref = truth_at(intel_head, fe.stamp_ns)
    fe_err = geo.trajectory_errors(fe.poses, ref)
    graph = build_graph(fe, cfg.backend, scans=loop_scans(intel_head, fe, cfg))
    sol = GlobalSolver(graph, solver_config(fe, cfg)).solve()
    gl_err = geo.trajectory_errors(sol.poses, ref)
    kept = int(np.sum(sol.loop_weight > 0.5))
    assert len(graph.loops) >= 20 and kept >= 0.5 * len(graph.loops), (len(graph.loops), kept)
    assert gl_err["ate_rmse_m"] <= fe_err["ate_rmse_m"], (gl_err, fe_err)
    assert gl_err["rpe_per_10m"] <= 0.01, gl_err  # the goal: drift within 1 % of distance
