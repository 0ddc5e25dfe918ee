"""``mapreview simulate|info|process|serve|export`` — the only place errors become exit codes.

Each command is a parser plus a ``_cmd_*`` function that unpacks options into a
:class:`~mapreview.config.Config` and calls the stage; the stages never print or exit. The
modules a command calls are named at the top and loaded when that command runs
(:func:`mapreview.lazy.lazy_module`): ``--help`` loads the parser alone, ``info`` the log readers.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mapreview.config import Config
from mapreview.errors import MapReviewError
from mapreview.lazy import lazy_module

# The commands' modules, loaded when their command runs: `mapreview --help` and `mapreview
# info` (and a typo's error) start without the pipeline, the simulator, Dask or the app.
if TYPE_CHECKING:
    import tqdm

    from mapreview import batch, logs, pipeline, sim
    from mapreview.logs import report as log_report
    from mapreview.web import app
else:
    tqdm = lazy_module("tqdm")
    batch = lazy_module("mapreview.batch")
    logs = lazy_module("mapreview.logs")
    log_report = lazy_module("mapreview.logs.report")
    pipeline = lazy_module("mapreview.pipeline")
    sim = lazy_module("mapreview.sim")
    app = lazy_module("mapreview.web.app")

log = logging.getLogger("mapreview")


def _load_config(args: argparse.Namespace) -> Config:
    config = Config.load(args.config) if getattr(args, "config", None) else Config()
    if hasattr(args, "scan_topic"):
        config = config.with_overrides(
            "logs",
            scan_topic=args.scan_topic,
            imu_topic=args.imu_topic,
            height_topic=args.height_topic,
            truth_topic=args.truth_topic,
            echo=args.echo,
        )
    return config


def _add_log_options(p: argparse.ArgumentParser, logs_help: str = "log file(s) of one flight: .bag, .mcap, .db3, a ROS2 bag folder or a CARMEN .log/.clf (plain or .gz)") -> None:
    p.add_argument("logs", nargs="+", type=Path, help=logs_help)
    p.add_argument("--config", type=Path, help="YAML or TOML configuration file")
    p.add_argument("--scan-topic", help="laser topic, when the log has several (default: a horizontal/front-looking name, then the /tf_static mounting, then most messages)")
    p.add_argument("--imu-topic", help="IMU topic, when the log has several")
    p.add_argument("--height-topic", help="height topic (Range, FluidPressure or pose)")
    p.add_argument("--truth-topic", help="ground-truth pose topic")
    p.add_argument("--echo", choices=["first", "strongest", "last"], help="MultiEchoLaserScan echo")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"should be at least 1, got {value}")
    return value


def _cmd_info(args: argparse.Namespace) -> int:
    config = _load_config(args)
    # info describes a log whatever it holds: a role with several candidates is reported, not refused
    flight = logs.open_flight(args.logs, config.logs, progress=not args.json and sys.stderr.isatty(), lenient=True)
    if args.json:
        print(json.dumps(log_report.info_dict(flight), indent=2))
    else:
        print(log_report.format_info(flight))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    config = _load_config(args)
    # The output's suffix chooses the container unless --format says otherwise.
    fmt = args.format or {".bag": "bag", ".mcap": "mcap"}.get(Path(args.out).suffix)
    overrides = {
        "scenario": args.scenario,
        "seed": args.seed,
        "duration_s": args.duration,
        "format": fmt,
        "laser_rate_hz": args.laser_rate,
        "controller_feedback": args.feedback,
    }
    config = config.with_overrides("sim", **overrides)
    # The simulator records; the front-end that feeds its controller comes from the pipeline.
    estimator = pipeline.log_estimator() if config.sim.controller_feedback == "frontend" else None
    result = sim.simulate(config.sim, args.out, report_dir=args.report, estimator=estimator)
    print(result.summary())
    return 0


@contextlib.contextmanager
def _rare_full_collections() -> Iterator[None]:
    """Python's full garbage collections ten times rarer (the third threshold at least 100)
    while a command runs. In ``process`` they are walks over the objects that the libraries'
    imports create (numba's, SciPy's, Open3D's, a million or so, all alive to the end): 3–4
    of them, 0.2–0.3 s of CPU, finding some tens to hundreds of objects to free; the peak RSS
    is the same without them (the sample log, ``datmo_parallel.bag``)."""
    g0, g1, g2 = gc.get_threshold()
    gc.set_threshold(g0, g1, max(g2, 100))
    try:
        yield
    finally:
        gc.set_threshold(g0, g1, g2)


def _cmd_process(args: argparse.Namespace) -> int:
    config = _load_config(args)
    with _rare_full_collections():
        result = pipeline.process(args.logs, config, out_dir=args.out, progress=True, use_cache=not args.no_cache)
    print(result.summary())
    return 0


#: exit code of a campaign whose every flight ran but some failed (1 stays "could not run")
EXIT_FAILED_FLIGHTS = 3


def _cmd_batch(args: argparse.Namespace) -> int:
    config = _load_config(args)
    if not args.verbose:  # Dask's own start/stop chatter; the bar and the summary say what matters
        for handler in logging.getLogger().handlers:
            handler.addFilter(lambda r: r.levelno >= logging.WARNING or not r.name.startswith("distributed"))
    bar = None

    def progress(row: dict[str, Any], done: int, failed: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm.tqdm(total=total, unit="flight", desc="campaign", dynamic_ncols=True)
        bar.update(1)
        bar.set_postfix_str(f"done {done}, failed {failed}")
        if row["status"] == "failed" and not row.get("reused"):
            bar.write(f"FAILED {row['flight']}: {row['error']} — {row['remedy']}", file=sys.stderr)

    try:
        result = batch.run_batch(
            args.logs, args.out, config, scheduler=args.scheduler, workers=args.workers,
            use_cache=not args.no_cache, retry_failed=args.retry_failed, progress=progress,
            announce=lambda text: print(text, file=sys.stderr, flush=True),
        )
    finally:
        if bar is not None:
            bar.close()
    print(result.summary())
    return EXIT_FAILED_FLIGHTS if result.failed else 0


def _cmd_serve(args: argparse.Namespace) -> int:
    config = _load_config(args)
    config = config.with_overrides(
        "web", host=args.host, port=args.port, token=args.token,
        allowed_origins=args.allow_origin or None, logs_root=str(args.logs_root) if args.logs_root else None,
    )
    if args.review_db:
        config = config.with_overrides("review", db_path=str(args.review_db))
    app.serve(args.logs, config, out_dir=args.out, announce=lambda text: print(text, file=sys.stderr, flush=True))
    # Stopped by Ctrl-C with every decision saved: end the process here. The interpreter's
    # teardown of the loaded logs' objects (and of a log still processing) took seconds.
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(0)


def _cmd_export(args: argparse.Namespace) -> int:
    written = pipeline.export_review(args.review, formats=args.format, out_dir=args.out, trajectory=args.trajectory)
    for path in written:
        print(path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mapreview", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="what a flight log holds, and what is wrong with it")
    _add_log_options(p)
    p.add_argument("--json", action="store_true", help="print JSON for machines")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("simulate", help="fly the paper's quadrotor through a generated forest and record a log")
    p.add_argument("--out", type=Path, required=True, help="output log (.mcap or .bag)")
    p.add_argument("--config", type=Path, help="YAML or TOML configuration file (section sim)")
    p.add_argument("--scenario", choices=["forest", "indoor"])
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=float, help="flight duration in seconds")
    p.add_argument("--format", choices=["mcap", "bag"])
    p.add_argument("--laser-rate", type=float, help="laser rate in Hz (10 or 40)")
    p.add_argument("--feedback", choices=["truth", "frontend"], help="what the controller is fed")
    p.add_argument("--report", type=Path, help="folder for the tracking report (figure + JSON)")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("process", help="run the whole pipeline headless and write the output contract")
    _add_log_options(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-cache", action="store_true", help="recompute every stage (and refresh the cache)")
    p.set_defaults(func=_cmd_process)

    p = sub.add_parser("batch", help="process a campaign of many flights on Dask and rank them for review",
                       description="Every log found is processed as its own flight into OUT/<flight>/ (as `process` does, plus report.html); "
                                   "OUT/index.html, campaign.csv and campaign.json list them, those that need a person first. "
                                   f"Exit code 0 when every flight is done, {EXIT_FAILED_FLIGHTS} when some failed, 1 when the campaign could not run.")
    _add_log_options(p, "logs (one flight each) or folders searched for them")
    p.add_argument("--out", type=Path, required=True, help="campaign folder (one folder per flight, plus the summary)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://host:8786 (default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=_positive_int, metavar="N", help="worker processes of the LocalCluster (default: one per core, at most one per flight)")
    p.add_argument("--no-cache", action="store_true", help="recompute every flight, finished ones too")
    p.add_argument("--retry-failed", action="store_true", help="run again the flights whose logs failed before (they are skipped while log, settings and code are unchanged)")
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("serve", help="review the flight in the browser")
    _add_log_options(p, "log file(s) of one flight (.bag, .mcap, .db3, a ROS2 bag folder or a CARMEN .log/.clf), or a campaign folder of `mapreview batch`")
    p.add_argument("--host", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8080)")
    p.add_argument("--out", type=Path, help="output folder (default: out/<log name>)")
    p.add_argument("--review-db", type=Path, help="review database (default: review.sqlite in the output folder)")
    p.add_argument("--token", help="access token the page must carry (default: none on 127.0.0.1; a new one, printed, on any other --host)")
    p.add_argument("--allow-origin", action="append", metavar="ORIGIN", help="another origin that may connect, e.g. https://review.example.org behind a reverse proxy (repeatable; default: the page's own)")
    p.add_argument("--logs-root", type=Path, help="folder the Log tab may open logs from (default: the folder of the served log)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("export", help="export the maps of a reviewed flight")
    p.add_argument("review", type=Path, help="output folder of `process`/`serve` or its review.sqlite")
    p.add_argument("--format", nargs="+", default=["all"], help="ply pcd las laz pgm trees-csv geojson tum kitti g2o mcap html, or all")
    p.add_argument("--trajectory", default="reviewed", choices=["frontend", "window", "global", "reviewed"])
    p.add_argument("--out", type=Path, help="output folder (default: the review's folder)")
    p.set_defaults(func=_cmd_export)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except MapReviewError as exc:
        text = " ".join(str(exc).split())  # one line, whatever a library put into the message
        print(f"mapreview {args.command}: error: {text}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (`mapreview info LOG | head`): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def console() -> None:
    """The ``mapreview`` program (the console script, ``python -m mapreview.cli``): :func:`main`,
    then exit without the interpreter's last garbage collections. After a command every object
    is still alive (numba's and LLVM's compiled code, Open3D, SciPy, the stages' results); the
    collections at exit walk them all and run their finalizers, about 0.5 s of CPU on a short
    log, a fifth of its whole ``process``. Frozen (:func:`gc.freeze`), they are left to the
    operating system; exit handlers still run, and the output files are complete and closed
    before :func:`main` returns."""
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    console()
