"""``mapreview batch``: a campaign of flights on Dask distributed — isolation of a bad log, the
exit code, resuming without redoing finished flights, a worker killed mid-task, a scheduler and
a worker started with the ``dask`` command line, and the triage order."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mapreview import cli
from mapreview.campaign import find_logs, plan, sort_rows, triage_key
from mapreview.config import Config, SimConfig

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
DASK = str(Path(sys.executable).with_name("dask"))


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _campaign(out: Path) -> dict:
    return json.loads((out / "campaign.json").read_text())


def _starts(folder: Path) -> list[str]:
    """The pids that started this flight, from its batch.log (one line per start)."""
    text = (folder / "batch.log").read_text() if (folder / "batch.log").exists() else ""
    return re.findall(r"processing .* in process (\d+)", text)


def _wait(condition, timeout_s: float = 300.0, what: str = "condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


# ------------------------------------------------------------------------------------------
# a campaign of two short simulated flights, the sample indoor log, two real logs and a corrupt
# log on 2 workers (the sample forest log alone takes 40-150 s on the loaded test machine)


@pytest.fixture(scope="module")
def short_flights(tmp_path_factory):
    from mapreview.sim import simulate

    folder = tmp_path_factory.mktemp("flights")
    for seed in (1, 2, 3):
        simulate(SimConfig(seed=seed, duration_s=20.0, laser_beams=361, area_m=[40.0, 30.0]), folder / f"short{seed}.mcap")
    return folder


@pytest.fixture(scope="module")
def campaign(real_data, sample_logs, short_flights, tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    logs = [
        short_flights / "short1.mcap",
        short_flights / "short2.mcap",
        sample_logs / "indoor.mcap",
        real_data / "datmo_intersection.bag",
        real_data / "scan_tools_demo.bag",
        real_data / "bad_scan_tools_demo_corrupt_index.bag",
    ]
    code = cli.main(["batch", *map(str, logs), "--out", str(out), "--workers", "2"])
    return out, logs, code


def test_campaign_five_done_one_failed(campaign):
    out, logs, code = campaign
    assert code == cli.EXIT_FAILED_FLIGHTS == 3  # "done with failures", distinct from 1 ("could not run")
    doc = _campaign(out)
    rows = doc["flights"]
    assert (doc["done"], doc["failed"]) == (5, 1)
    assert {r["flight"] for r in rows} == {"short1", "short2", "indoor", "datmo_intersection", "scan_tools_demo", "bad_scan_tools_demo_corrupt_index"}
    bad = next(r for r in rows if r["status"] == "failed")
    assert bad["flight"] == "bad_scan_tools_demo_corrupt_index"
    assert "index" in bad["error"] and "damaged" in bad["error"]
    assert "reindex" in bad["remedy"]
    assert bad["error_kind"] == "input"
    # every done flight is a complete process output folder with its HTML report, in its own process
    pids = set()
    for r in rows:
        if r["status"] != "done":
            continue
        folder = out / r["flight"]
        report = json.loads((folder / "report.json").read_text())
        assert (out / r["report"]).is_file() and r["report"] == f"{r['flight']}/report.html"
        assert report["counts"]["loop_candidates"] == r["loops"] == r["loops_kept"] + r["loops_dropped"]
        assert r["duration_s"] == pytest.approx(report["duration_s"]) and r["distance_m"] > 0
        for f in ("trajectory_global.tum", "map.ply", "trees.csv", "loop_closures.csv", "config.yaml"):
            assert (folder / f).is_file()
        pids.add(r["worker_pid"])
    assert os.getpid() not in pids  # the work ran on Dask's worker processes
    indoor = next(r for r in rows if r["flight"] == "indoor")
    assert indoor["loops"] >= 20 and indoor["max_suspicion"] > 0 and indoor["distance_m"] > 50


def test_campaign_summary_is_in_triage_order(campaign):
    out, _logs, _code = campaign
    rows = _campaign(out)["flights"]
    assert rows == sort_rows(rows) and [r["rank"] for r in rows] == list(range(1, len(rows) + 1))
    assert rows[0]["status"] == "failed"  # nothing usable: first
    done = [r for r in rows if r["status"] == "done"]
    keys = [(-r["warnings"], -r["max_suspicion"]) for r in done]
    assert keys == sorted(keys)
    csv_lines = (out / "campaign.csv").read_text().splitlines()
    assert [line.split(",")[1] for line in csv_lines[1:]] == [r["flight"] for r in rows]
    page = (out / "index.html").read_text()
    links = re.findall(r'href="([^"]+)/report.html"', page)
    assert links == [r["flight"] for r in done]
    assert page.index("bad_scan_tools_demo_corrupt_index") < page.index(f'href="{done[0]["flight"]}/')


def test_rerun_does_no_work_and_resumes_an_interrupted_flight(campaign, real_data, sample_logs):
    out, logs, _code = campaign
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/report.json")} | {p: p.stat().st_mtime_ns for p in out.glob("*/failure.json")}
    starts = {p.name: _starts(p) for p in out.iterdir() if p.is_dir()}
    assert len(before) == 6
    code = cli.main(["batch", *map(str, logs), "--out", str(out), "--workers", "2"])
    assert code == 3
    rows = _campaign(out)["flights"]
    assert all(r["reused"] for r in rows)
    assert {p: p.stat().st_mtime_ns for p in before} == before  # nothing rewritten
    assert {p.name: _starts(p) for p in out.iterdir() if p.is_dir()} == starts  # nothing started

    # a batch killed while writing a flight leaves it without report.json: only that one runs
    # again, and its stages come from the flight's cache
    (out / "datmo_intersection" / "report.json").unlink()
    code = cli.main(["batch", *map(str, logs), "--out", str(out), "--workers", "1"])
    assert code == 3
    again = {r["flight"]: r for r in _campaign(out)["flights"]}
    assert not again["datmo_intersection"]["reused"]
    assert all(r["reused"] for name, r in again.items() if name != "datmo_intersection")
    assert len(_starts(out / "datmo_intersection")) == len(starts["datmo_intersection"]) + 1
    report = json.loads((out / "datmo_intersection" / "report.json").read_text())
    assert all(report["cached"].values()), report["cached"]
    for name in ("short1", "short2", "indoor", "scan_tools_demo", "bad_scan_tools_demo_corrupt_index"):
        assert _starts(out / name) == starts[name]


# ------------------------------------------------------------------------------------------
# a worker killed mid-task


def test_worker_killed_mid_task_still_finishes_every_flight(short_flights, tmp_path):
    from distributed import Client, LocalCluster

    from mapreview.batch import run_batch

    out = tmp_path / "campaign"
    killed: dict = {}

    def kill_first_started() -> None:
        folder = _wait(lambda: next((p.parent for p in out.glob("*/batch.log") if _starts(p.parent)), None), what="a flight to start")
        pid = int(_starts(folder)[0])
        killed["flight"], killed["pid"] = folder.name, pid
        os.kill(pid, signal.SIGKILL)

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, Client(cluster) as client:
        worker_pids = set(client.run(os.getpid).values())
        killer = threading.Thread(target=kill_first_started, daemon=True)
        killer.start()
        logs = [short_flights / "short1.mcap", short_flights / "short3.mcap"]
        result = run_batch(logs, out, Config(), scheduler=cluster.scheduler_address)
        killer.join(5.0)
        assert killed["pid"] in worker_pids  # a worker process was killed, not a bystander
        client.wait_for_workers(2, timeout=120)  # the nanny put a new one in its place
        assert killed["pid"] not in set(client.run(os.getpid).values())
    assert [r["status"] for r in result.rows] == ["done"] * 2
    starts = _starts(out / killed["flight"])
    assert len(starts) >= 2 and int(starts[0]) == killed["pid"] != int(starts[-1])  # run again elsewhere
    assert (out / killed["flight"] / "report.json").is_file()


# ------------------------------------------------------------------------------------------
# a scheduler and a worker started with the dask command line


@pytest.fixture()
def dask_cli_cluster(tmp_path):
    procs = []
    try:
        sched = subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"],
                                 stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path)
        procs.append(sched)
        address = None
        t0 = time.monotonic()
        while address is None and time.monotonic() - t0 < 120:
            line = sched.stderr.readline()
            if not line and sched.poll() is not None:
                raise AssertionError("dask scheduler exited")
            m = re.search(r"Scheduler at:\s+(tcp://\S+)", line)
            address = m.group(1) if m else None
        assert address, "no scheduler address printed"
        threading.Thread(target=sched.stderr.read, daemon=True).start()  # keep its pipe drained
        worker = subprocess.Popen([DASK, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(), cwd=tmp_path)
        procs.append(worker)
        from distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(1, timeout=120)
            pid = next(iter(client.run(os.getpid).values()))
        yield address, worker.pid, pid
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_batch_on_a_scheduler_and_worker_started_with_the_dask_cli(dask_cli_cluster, real_data, tmp_path):
    address, worker_cli_pid, worker_pid = dask_cli_cluster
    out = tmp_path / "campaign"
    run = subprocess.run([PYTHON, "-m", "mapreview.cli", "batch", str(real_data / "datmo_intersection.bag"), "--out", str(out), "--scheduler", address],
                         capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"at {address}" in run.stderr
    assert "1 done, 0 failed" in run.stdout
    (row,) = _campaign(out)["flights"]
    assert row["status"] == "done" and row["worker_pid"] == worker_pid != worker_cli_pid
    assert (out / "datmo_intersection" / "report.html").is_file()


def test_unreachable_scheduler_is_one_error_line(real_data, tmp_path, capsys, monkeypatch):
    import socket

    from mapreview import batch

    monkeypatch.setattr(batch, "CONNECT_TIMEOUT", "2s")
    with socket.socket() as s:  # a port with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = cli.main(["batch", str(real_data / "datmo_intersection.bag"), "--out", str(tmp_path / "c"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 1
    assert err.startswith("mapreview batch: error: cannot reach the Dask scheduler") and "dask scheduler" in err


# ------------------------------------------------------------------------------------------
# finding the logs and ordering the flights (no Dask)


def test_find_logs_takes_what_the_readers_accept(real_data, tmp_path):
    import shutil

    (tmp_path / "day1" / "ros2bag").mkdir(parents=True)
    (tmp_path / "day1" / "ros2bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp_path / "day1" / "ros2bag" / "x.db3").write_bytes(b"SQLite format 3\x00")
    shutil.copy(real_data / "datmo_intersection.bag", tmp_path / "day1" / "flight_a.bag")
    shutil.copy(real_data / "datmo_intersection.bag", tmp_path / "renamed_log")  # no suffix: found by content
    (tmp_path / "empty.bag").write_bytes(b"")  # named like a log: a flight, which will fail
    (tmp_path / "notes.txt").write_text("not a log\n")
    (tmp_path / "out").mkdir()
    shutil.copy(real_data / "datmo_intersection.bag", tmp_path / "out" / "inside_output.bag")
    (tmp_path / "old_campaign" / "f").mkdir(parents=True)  # an earlier output folder: its maps.mcap is no flight
    (tmp_path / "old_campaign" / "f" / "report.json").write_text("{}")
    shutil.copy(ROOT / "sample_logs" / "indoor.mcap", tmp_path / "old_campaign" / "f" / "maps.mcap")
    found = find_logs([tmp_path], exclude=[tmp_path / "out"])
    names = sorted(p.relative_to(tmp_path).as_posix() for p in found)
    assert names == ["day1/flight_a.bag", "day1/ros2bag", "empty.bag", "renamed_log"]
    carmen = sorted(p.name for p in find_logs([real_data / "carmen"]))  # CARMEN text logs, by content
    assert carmen == ["aces-corrected.log.gz", "freiburg-101-corrected.log.gz", "intel-corrected.log.gz"]
    assert [j.name for j in plan([real_data / "carmen" / n for n in carmen])] == ["aces-corrected", "freiburg-101-corrected", "intel-corrected"]


def test_plan_gives_distinct_folder_names(tmp_path):
    logs = [tmp_path / "a" / "f.bag", tmp_path / "b" / "f.bag", tmp_path / "f.mcap", tmp_path / "g.clf.gz"]
    assert [j.name for j in plan(logs)] == ["f", "b_f", f"{tmp_path.name}_f", "g"]


def test_triage_order_warnings_then_suspicion():
    rows = [
        {"flight": "calm", "status": "done", "warnings": 0, "max_suspicion": 0.2, "loops_dropped": 0},
        {"flight": "warned", "status": "done", "warnings": 1, "max_suspicion": 0.1, "loops_dropped": 0},
        {"flight": "broken", "status": "failed", "warnings": 0, "max_suspicion": 0.0},
        {"flight": "suspicious", "status": "done", "warnings": 0, "max_suspicion": 2.5, "loops_dropped": 3},
    ]
    assert [r["flight"] for r in sorted(rows, key=triage_key)] == ["broken", "warned", "suspicious", "calm"]


# ------------------------------------------------------------------------------------------
# `mapreview serve DIR` on a campaign folder


def test_serve_on_a_campaign_folder_picks_flights_in_triage_order(campaign):
    from mapreview.web.app import ReviewApp

    out, _logs, _code = campaign
    rows = _campaign(out)["flights"]
    app = ReviewApp([out], Config().with_overrides("web", port=0)).start()
    try:
        first = next(r for r in rows if r["status"] == "done")  # the reviewable flight most in need
        assert app.out_dir == out / first["flight"]
        assert app.wait_ready(300), app.error
        assert all(app.result.cached.values())  # the batch's cache, not a new run
        labels = app.flight_labels()
        assert [label.split(" — ")[0] for label in labels] == [f"{r['rank']}. {r['flight']}" for r in rows]
        assert list(app.ui.flight.options) == labels and app.ui.flight.value == labels[rows.index(first)]
        failed = next(k for k, r in enumerate(rows) if r["status"] == "failed")
        app.open_flight(failed)  # a failed flight cannot be reviewed: nothing changes
        assert app.state == "ready" and app.out_dir == out / first["flight"]
        k = next(k for k, r in enumerate(rows) if r["flight"] == "datmo_intersection")
        app.open_flight(k)
        assert app.wait_ready(300), app.error
        assert app.out_dir == out / "datmo_intersection"
        assert app.store.path == out / "datmo_intersection" / "review.sqlite"
        assert all(app.result.cached.values())
    finally:
        app.stop()
