"""``mapreview batch``: every flight of a campaign through ``process``, as Dask tasks.

Each log is one task: :func:`process_flight` runs :func:`mapreview.pipeline.process` into
``DIR/<flight>/`` (the same outputs and cache as ``mapreview process LOG --out DIR/<flight>``,
plus ``report.html``) and returns the flight's row. The tasks run on Dask distributed — a
``LocalCluster`` of worker processes on this machine unless a scheduler's address is given —
so the same command spreads a campaign over several machines. Isolation: a task never raises
for a flight's own failure, it returns a failed row (problem and remedy); a worker that dies
mid-task is replaced and its task run again by Dask; a flight whose worker died too often
becomes a failed row. Resuming: finished flights (``report.json`` of the same log and
settings) and input errors that would recur are not submitted again.

Every worker and the client must see the logs and ``DIR`` under the same paths (one machine,
or a shared file system), and run the same mapreview.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mapreview import atomicio
from mapreview.campaign import (
    FAILURE_FILE,
    FlightJob,
    failed_row,
    failure_record,
    find_logs,
    finished,
    flight_row,
    known_failure,
    plan,
    sort_rows,
    write_summary,
)
from mapreview.config import Config
from mapreview.errors import BatchError, LogError
from mapreview.maps.export import writable_dir
from mapreview.pipeline import process

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

#: what each flight folder gets: the output contract plus the HTML report the index links to
BATCH_FORMATS = ("ply", "pgm", "trees-csv", "tum", "g2o", "html")
#: a task that raised outside the flight's own error handling is run again this many times
RETRIES = 2
#: how long to try reaching a scheduler given with ``--scheduler``
CONNECT_TIMEOUT = "15s"
#: ``progress(row, done, failed, total)`` after each flight
BatchProgress = Callable[[dict[str, Any], int, int, int], None]


@dataclass
class BatchResult:
    """The campaign's rows in triage order and where they were written."""

    out_dir: Path
    rows: list[dict[str, Any]]
    files: list[Path] = field(default_factory=list)
    dashboard: str | None = None

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "failed"]

    @property
    def done(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "done"]

    def summary(self) -> str:
        reused = sum(bool(r.get("reused")) for r in self.rows)
        lines = [
            f"campaign of {len(self.rows)} flight(s): {len(self.done)} done, {len(self.failed)} failed"
            + (f" ({reused} from an earlier run)" if reused else ""),
            f"  triage page: {self.out_dir / 'index.html'} (also campaign.csv, campaign.json)",
        ]
        for r in self.rows[:10]:
            if r["status"] == "failed":
                lines.append(f"  FAILED {r['flight']}: {r['error']} — {r['remedy']}")
            elif r.get("warnings"):
                lines.append(f"  WARNING {r['flight']}: {r['warning']}")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# the task


@contextmanager
def _flight_log(folder: Path) -> Iterator[None]:
    """The flight's log records (this thread's only) go to ``folder/batch.log``, not to the
    worker's terminal."""
    logger = logging.getLogger("mapreview")
    handler = logging.FileHandler(folder / "batch.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    thread = threading.get_ident()
    handler.addFilter(lambda record: record.thread == thread)
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        handler.close()


def process_flight(job: FlightJob, out_dir: str, config: Config, use_cache: bool = True) -> dict[str, Any]:
    """Run one flight into ``out_dir/<job.name>`` and return its row; the flight's own failure
    (any exception) is recorded in its folder and returned as a failed row, never raised."""
    folder = Path(out_dir) / job.name
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        atomicio.unlink(folder / FAILURE_FILE)
        with _flight_log(folder):
            log.info("flight %s: processing %s in process %d", job.name, ", ".join(map(str, job.paths)), os.getpid())
            result = process(list(job.paths), config, out_dir=folder, use_cache=use_cache, formats=BATCH_FORMATS)
        row = flight_row(job.name, result.report)
    except Exception as exc:  # isolation: this flight fails, the campaign goes on
        record = failure_record(job, config, exc)
        try:
            atomicio.write_text(folder / FAILURE_FILE, _dumps(record))
        except OSError:
            pass
        row = failed_row(record)
    row["time_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0  # the worker process's CPU (one task at a time per worker)
    row["worker_pid"] = os.getpid()
    return row


def _dumps(data: Any) -> str:
    import json

    return json.dumps(data, indent=2, default=str)


# --------------------------------------------------------------------------------------------
# the campaign


def _bokeh() -> bool:
    """Whether Dask's dashboard can be served here (it needs bokeh)."""
    try:
        import bokeh  # type: ignore[import-not-found,unused-ignore]  # noqa: F401  (optional)
    except ImportError:
        return False
    return True


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None, *, n_tasks: int = 1) -> Iterator[Client]:
    """A ``distributed.Client``: to the scheduler at ``scheduler`` (``tcp://host:port``), or to
    a new ``LocalCluster`` of ``workers`` single-threaded worker processes (default: one per
    core, at most one per task). BatchError when the scheduler cannot be reached."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise BatchError(
                f"cannot reach the Dask scheduler at {scheduler} ({type(exc).__name__}: {exc}) — start one with "
                "`dask scheduler` and workers with `dask worker ADDRESS`, or leave --scheduler out to run on this machine"
            ) from exc
        with client:
            yield client
        return
    n = workers or max(1, min(os.cpu_count() or 1, n_tasks))
    with LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True,
        dashboard_address=":0" if _bokeh() else None,
        memory_limit=0,  # a flight's peak is its own business; the nanny must not kill it for it
    ) as cluster, Client(cluster) as client:
        yield client


def run_batch(
    inputs: Sequence[str | Path],
    out_dir: str | Path,
    config: Config | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    use_cache: bool = True,
    retry_failed: bool = False,
    progress: BatchProgress | None = None,
    announce: Callable[[str], None] | None = None,
) -> BatchResult:
    """Process every log found in ``inputs`` as its own flight into ``out_dir`` on Dask and
    write the campaign summary. Flights already finished under the same settings are not run
    again (nor input errors that would recur, unless ``retry_failed``); with ``use_cache``
    false every flight is recomputed."""
    from distributed import as_completed

    config = (config or Config()).checked()
    out = writable_dir(out_dir).resolve()
    logs = find_logs(inputs, exclude=[out])
    if not logs:
        raise BatchError(f"no flight logs found in {', '.join(map(str, inputs))} — give log files (.bag, .mcap, .db3, CARMEN .log/.clf), ROS 2 bag folders, or folders holding them")
    jobs = plan(logs)
    rows: dict[str, dict[str, Any]] = {}
    pending: list[FlightJob] = []
    for job in jobs:
        folder = out / job.name
        if not job.paths[0].exists():
            rows[job.name] = failed_row(failure_record(job, config, LogError(job.paths[0], "no such file or folder", "check the path of the log")))
        elif use_cache and (done := finished(folder, job, config)) is not None:
            rows[job.name] = flight_row(job.name, done, reused=True)
        elif use_cache and not retry_failed and (rec := known_failure(folder, job, config)) is not None:
            rows[job.name] = failed_row(rec, reused=True)
        else:
            pending.append(job)
    total = len(jobs)
    tally = {"done": 0, "failed": 0}

    def report(row: dict[str, Any]) -> None:
        tally[row["status"]] += 1
        if progress:
            progress(row, tally["done"], tally["failed"], total)

    meta = {"out_dir": str(out), "config_digest": config.digest()}
    for row in list(rows.values()):
        report(row)
    result = BatchResult(out_dir=out, rows=[])
    if pending:
        with dask_client(scheduler, workers, n_tasks=len(pending)) as client:
            result.dashboard = _dashboard(client)
            if announce:
                announce(f"Dask: {len(client.scheduler_info(n_workers=-1).get('workers', {}))} worker(s) at {client.scheduler.address if client.scheduler else '?'}"
                         + (f", dashboard {result.dashboard}" if result.dashboard else ""))
            futures = {
                client.submit(process_flight, job, str(out), config, use_cache, key=f"flight-{job.name}-{time.time_ns()}", retries=RETRIES, pure=False): job
                for job in pending
            }
            for future in as_completed(futures):
                job = futures[future]
                try:
                    row = future.result()
                except Exception as exc:  # the task itself was lost (KilledWorker, cancelled)
                    row = failed_row(failure_record(job, config, _lost(exc)))
                rows[job.name] = row
                write_summary(out, list(rows.values()), meta=meta)  # a killed batch leaves a current summary
                report(row)
    result.rows = sort_rows(rows.values())
    result.files = write_summary(out, result.rows, meta=meta)
    return result


def _lost(exc: BaseException) -> BaseException:
    from distributed.scheduler import KilledWorker

    if isinstance(exc, KilledWorker):
        return RuntimeError(
            f"the worker running this flight died each time it was tried ({exc}); it may run out of memory "
            "or crash on this log — run `mapreview process` on it alone to see why"
        )
    return exc


def _dashboard(client: Client) -> str | None:
    """The Dask dashboard's address, when the scheduler serves one."""
    try:
        if "dashboard" not in client.scheduler_info(n_workers=0).get("services", {}):
            return None
        return str(client.dashboard_link) if client.dashboard_link else None
    except Exception:  # the link is a convenience, never a reason to stop
        return None
