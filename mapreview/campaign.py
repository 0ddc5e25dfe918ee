"""A survey campaign: the flights of many logs, their state on disk, and the triage table.

A campaign folder ``DIR`` holds one folder per flight (``DIR/<flight>/``, the output contract of
``mapreview process`` with its own cache and ``report.html``) and the summary of them all:
``campaign.csv``, ``campaign.json`` and ``index.html``, one row per flight sorted by how much it
needs a person. This module finds the logs, names the flights, tells finished flights from
unfinished ones and writes the summary; :mod:`mapreview.batch` runs the flights on Dask.
No Dask here, so the review app can read a campaign without it.
"""

from __future__ import annotations

import csv
import gzip
import html
import io
import json
import os
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapreview import atomicio
from mapreview.config import Config
from mapreview.errors import LogError, MapReviewError
from mapreview.logs.carmen import GZIP_MAGIC, KEYWORDS
from mapreview.logs.sources import detect_kind
from mapreview.pipeline import code_digest, log_digest

#: files whose name says "flight log": when their content is no known log they are still
#: flights (failed ones, with the reader's error), not silently skipped
LOG_SUFFIXES = (".bag", ".mcap", ".db3", ".clf", ".clf.gz")
#: suffixes left out of a flight's name (``intel.log.gz`` → ``intel``)
NAME_SUFFIXES = (*LOG_SUFFIXES, ".log.gz", ".log", ".gz")
#: the config sections that change a flight's outputs (those of the pipeline's last stage)
PROCESS_SECTIONS = ("logs", "frontend", "backend", "maps")
#: a flight folder's record of its last failure (removed when the flight succeeds)
FAILURE_FILE = "failure.json"
SUMMARY_FILES = ("campaign.json", "campaign.csv", "index.html")

CSV_COLUMNS = (
    "rank", "flight", "status", "warnings", "max_suspicion", "loops", "loops_kept", "loops_dropped",
    "duration_s", "distance_m", "keyframes", "landmarks_kept", "landmarks_rejected",
    "contour_spread_m", "duplicate_stems", "revisit_nn_m", "point_entropy_bits", "hit_cells",
    "fallback", "warning", "validation_warnings", "error", "remedy", "report", "logs", "reused",
)


@dataclass(frozen=True)
class FlightJob:
    """One flight of the campaign: ``name`` is its folder below the campaign folder."""

    name: str
    paths: tuple[Path, ...]


# --------------------------------------------------------------------------------------------
# finding the logs


def _is_log(path: Path) -> bool:
    try:
        kind = detect_kind(path)
    except LogError:
        return False
    return kind != "carmen" or _carmen_messages(path)


def _carmen_messages(path: Path) -> bool:
    """Whether a text file taken for CARMEN holds a CARMEN message line near its start: the
    reader also accepts a file that starts with a ``#`` comment, which in a folder search would
    take every Markdown README for a flight."""
    try:
        with open(path, "rb") as f:
            gz = f.read(2) == GZIP_MAGIC
        with (gzip.open(path, "rb") if gz else open(path, "rb")) as f:
            head = f.read(16384).decode("latin-1")
    except (OSError, EOFError, ValueError):
        return False
    starts = tuple(f"{k} " for k in KEYWORDS)  # at the line's start, as the logs write them
    return any(line.startswith(starts) for line in head.splitlines())


def _has_log_suffix(path: Path) -> bool:
    return path.name.lower().endswith(LOG_SUFFIXES)


def find_logs(inputs: Sequence[str | Path], *, exclude: Iterable[Path] = ()) -> list[Path]:
    """Every log below ``inputs``: a file or ROS 2 bag folder given is a log (whatever it
    holds: a bad one fails as its own flight); a folder is searched, recursively, for what the
    readers accept (:func:`mapreview.logs.sources.detect_kind`, by content) and for files named
    like logs. Hidden entries, the ``exclude`` folders (the campaign's own) and output folders of
    mapreview (holding ``report.json`` or ``campaign.json``) are skipped; a ROS 2 bag folder is
    one log, not searched further."""
    skip = {Path(p).resolve() for p in exclude}
    found: list[Path] = []

    def walk(folder: Path) -> None:
        try:
            entries = sorted(folder.iterdir())
        except OSError:
            return
        for entry in entries:
            if entry.name.startswith(".") or entry.resolve() in skip:
                continue
            if entry.is_dir():
                if (entry / "metadata.yaml").is_file():
                    found.append(entry)
                elif not any((entry / f).is_file() for f in ("report.json", "campaign.json")):
                    walk(entry)  # (an output folder of mapreview is not searched: its maps.mcap is no flight)
            elif entry.is_file() and (_has_log_suffix(entry) or _is_log(entry)):
                found.append(entry)

    for p in map(Path, inputs):
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            walk(p)
        else:
            found.append(p)
    unique: dict[Path, Path] = {}
    for p in found:
        unique.setdefault(p.resolve() if p.exists() else p.absolute(), p)
    return list(unique.values())


def flight_name(path: Path) -> str:
    """A flight's folder name: the log's name without its suffixes (``a.clf.gz`` → ``a``)."""
    name = path.name
    for suffix in sorted(NAME_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)] or name
    return Path(name).stem if Path(name).suffix else name


def _safe(name: str) -> str:
    return re.sub(r"[^\w.+-]", "_", name)


def plan(logs: Sequence[Path]) -> list[FlightJob]:
    """One job per log, with distinct folder names (a name taken by an earlier log gets the
    name of its parent folder in front, then a number)."""
    jobs, taken = [], set()
    for p in logs:
        base = _safe(flight_name(p))
        name, n = base, 1
        if name in taken or name in ("", ".", ".."):
            name = f"{_safe(p.absolute().parent.name)}_{base}"
        while name in taken:
            n += 1
            name = f"{base}_{n}"
        taken.add(name)
        jobs.append(FlightJob(name, (Path(p),)))
    return jobs


# --------------------------------------------------------------------------------------------
# state on disk


def config_digest(config: Config) -> str:
    return config.digest(*PROCESS_SECTIONS)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def finished(folder: Path, job: FlightJob, config: Config) -> dict[str, Any] | None:
    """The flight's ``report.json`` when ``folder`` holds a finished run of this log under
    these settings: ``report.json`` is written last, so its presence means complete; the log's
    digest and the settings (``config.yaml``) must match too. None otherwise."""
    report = _read_json(folder / "report.json")
    if report is None or not job.paths[0].exists():
        return None
    try:
        if report.get("log_digest") != log_digest(list(job.paths)):
            return None
        if config_digest(Config.load(folder / "config.yaml")) != config_digest(config):
            return None
    except (OSError, MapReviewError):
        return None
    return report


def failure_record(job: FlightJob, config: Config, exc: BaseException) -> dict[str, Any]:
    """What a failed flight's row says: the error's problem and remedy (a
    :class:`~mapreview.errors.MapReviewError` names both) or, for anything else, its type and
    message with "report a bug" as the remedy."""
    if isinstance(exc, MapReviewError):
        problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
        remedy = getattr(exc, "remedy", "") or ""
        if not getattr(exc, "problem", None) and " — " in problem:
            problem, remedy = problem.split(" — ", 1)
        kind = "input"
    else:
        problem = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        remedy = "report a bug with this log and the flight's batch.log"
        kind = "bug"
    try:
        digest = log_digest(list(job.paths))
    except OSError:
        digest = None
    return {
        "flight": job.name, "status": "failed", "logs": [str(p) for p in job.paths],
        "error": problem, "remedy": remedy, "error_type": type(exc).__name__, "error_kind": kind,
        "log_digest": digest, "config_digest": config_digest(config), "code_digest": code_digest(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def known_failure(folder: Path, job: FlightJob, config: Config) -> dict[str, Any] | None:
    """The failure recorded in ``folder`` when it would happen again: an input error (not a
    bug, not a lost worker) of the same log under the same settings and code."""
    rec = _read_json(folder / FAILURE_FILE)
    if rec is None or rec.get("error_kind") != "input":
        return None
    try:
        digest = log_digest(list(job.paths)) if job.paths[0].exists() else None
    except OSError:
        return None
    same = (rec.get("log_digest"), rec.get("config_digest"), rec.get("code_digest")) == (digest, config_digest(config), code_digest())
    return rec if same else None


# --------------------------------------------------------------------------------------------
# rows and the triage order


def flight_row(name: str, report: dict[str, Any], *, reused: bool = False) -> dict[str, Any]:
    """A finished flight's row of the campaign table, from its ``report.json``."""
    counts = report.get("counts", {})
    quality = report.get("quality", {}).get("global", {})
    warnings = report.get("warnings", [])
    suspicion = report.get("suspicion", [])
    rejected = counts.get("landmarks_rejected", {})
    issues = report.get("validation", {}).get("issues", [])
    loops, kept = int(counts.get("loop_candidates", 0)), int(counts.get("loops_kept", 0))
    return {
        "flight": name, "status": "done", "logs": report.get("logs", []),
        "warnings": len(warnings),
        "warning": "; ".join(w.get("message", "") for w in warnings),
        "fallback": report.get("trust", {}).get("fallback"),
        "max_suspicion": max((float(s["score"]) for s in suspicion), default=0.0),
        "suspicious_loops": [int(s["loop_id"]) for s in suspicion[:5]],
        "loops": loops, "loops_kept": kept, "loops_dropped": loops - kept,
        "duration_s": report.get("duration_s"), "distance_m": report.get("distance_m"),
        "keyframes": counts.get("keyframes"),
        "landmarks_kept": counts.get("landmarks_kept"),
        "landmarks_rejected": sum(rejected.values()) if isinstance(rejected, dict) else rejected,
        **{k: quality.get(k) for k in ("contour_spread_m", "duplicate_stems", "revisit_nn_m", "point_entropy_bits", "hit_cells")},
        "validation_warnings": sum(1 for i in issues if i.get("severity") in ("warning", "error")),
        "error": None, "remedy": None,
        "report": f"{name}/report.html",
        "reused": reused,
    }


def failed_row(record: dict[str, Any], *, reused: bool = False) -> dict[str, Any]:
    keep = ("flight", "status", "logs", "error", "remedy", "error_type", "error_kind")
    return {**{k: record.get(k) for k in keep}, "warnings": 0, "max_suspicion": 0.0, "report": None, "reused": reused}


def triage_key(row: dict[str, Any]) -> tuple[Any, ...]:
    """How much a flight needs a person, most first: failed flights (nothing usable), then
    those with back-end warnings (more first), then the most suspicious loop closure, then the
    loops the solver dropped, then the log's validation warnings; the name breaks ties."""
    return (
        row.get("status") != "failed",
        -int(row.get("warnings") or 0),
        -float(row.get("max_suspicion") or 0.0),
        -int(row.get("loops_dropped") or 0),
        -int(row.get("validation_warnings") or 0),
        str(row.get("flight")),
    )


def sort_rows(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    out = sorted(rows, key=triage_key)
    for k, row in enumerate(out, 1):
        row["rank"] = k
    return out


# --------------------------------------------------------------------------------------------
# the summary files


def write_summary(out_dir: Path, rows: Sequence[dict[str, Any]], *, meta: dict[str, Any] | None = None) -> list[Path]:
    """``campaign.json``, ``campaign.csv`` and ``index.html`` in ``out_dir``, each written
    atomically, rows in triage order."""
    rows = sort_rows(rows)
    done = sum(r["status"] == "done" for r in rows)
    doc = {"flights": rows, "done": done, "failed": len(rows) - done, **(meta or {})}
    files = [atomicio.write_text(out_dir / "campaign.json", json.dumps(doc, indent=2, default=str))]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({**row, "logs": " ".join(map(str, row.get("logs") or []))})
    files.append(atomicio.write_text(out_dir / "campaign.csv", buf.getvalue()))
    files.append(atomicio.write_text(out_dir / "index.html", index_html(rows, doc)))
    return files


def _cell(value: Any, digits: int = 3) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html.escape(str(value))


def index_html(rows: Sequence[dict[str, Any]], doc: dict[str, Any]) -> str:
    """The campaign's triage page: one row per flight, most in need of a person first, each
    linking to the flight's ``report.html``."""
    head = ("#", "flight", "status", "warnings", "max loop suspicion", "loops kept / dropped", "duration s",
            "distance m", "landmarks kept / out", "contour spread m", "duplicate stems", "revisit NN m",
            "entropy bits", "cells hit", "what to do")
    body = []
    for r in rows:
        name = html.escape(str(r["flight"]))
        link = f'<a href="{html.escape(r["report"])}">{name}</a>' if r.get("report") else name
        if r["status"] == "failed":
            todo = f"<b>{html.escape(str(r.get('error')))}</b> — {html.escape(str(r.get('remedy') or ''))}"
            cls = "failed"
        else:
            todo = html.escape(r.get("warning") or ("review the most suspicious loops" if r.get("loops") else ""))
            cls = "warn" if r.get("warnings") else ""
        cells = [
            str(r["rank"]), link, r["status"], _cell(r.get("warnings")), _cell(r.get("max_suspicion"), 2),
            f"{_cell(r.get('loops_kept'))} / {_cell(r.get('loops_dropped'))}" if r["status"] == "done" else "",
            _cell(r.get("duration_s"), 1), _cell(r.get("distance_m"), 1),
            f"{_cell(r.get('landmarks_kept'))} / {_cell(r.get('landmarks_rejected'))}" if r["status"] == "done" else "",
            _cell(r.get("contour_spread_m")), _cell(r.get("duplicate_stems")), _cell(r.get("revisit_nn_m")),
            _cell(r.get("point_entropy_bits"), 2), _cell(r.get("hit_cells")), todo,
        ]
        body.append(f'<tr class="{cls}">' + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>mapreview campaign</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
th, td {{ border: 1px solid #ccc; padding: 0.3em 0.5em; text-align: right; }}
td:nth-child(2), td:nth-child(3), td:last-child {{ text-align: left; }}
tr.failed {{ background: #fde2e2; }} tr.warn {{ background: #fff4d6; }}
</style></head><body>
<h1>Campaign: {doc['done']} flight(s) done, {doc['failed']} failed</h1>
<p>Sorted by how much each flight needs a person: failed flights, then back-end warnings (the
never-worse rule), then the most suspicious loop closure, then the loops the solver dropped.
Map figures are the truth-free ones of the global map (lower is better). Review a flight with
<code>mapreview serve {html.escape(str(doc.get('out_dir', 'DIR')))}</code>.</p>
<table><thead><tr>{''.join(f'<th>{h}</th>' for h in head)}</tr></thead>
<tbody>
{os.linesep.join(body)}
</tbody></table></body></html>
"""


def load_campaign(folder: str | Path) -> list[dict[str, Any]] | None:
    """The rows of the campaign in ``folder`` (triage order), or None when it is no campaign
    folder (no readable ``campaign.json``)."""
    doc = _read_json(Path(folder) / "campaign.json")
    if doc is None or not isinstance(doc.get("flights"), list):
        return None
    return sort_rows(r for r in doc["flights"] if isinstance(r, dict) and "flight" in r)
