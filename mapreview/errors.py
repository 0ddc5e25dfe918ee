"""The package's exceptions.

One base class, a few subclasses by stage. Messages name the input, the problem and what to do;
only ``mapreview.cli`` turns them into exit codes, and the web app shows them in the page.
"""

from __future__ import annotations

from pathlib import Path


class MapReviewError(Exception):
    """Base of every error that mapreview raises on purpose."""


class LogError(MapReviewError):
    """A flight log cannot be read: missing, unsupported, damaged, or without a needed stream.

    Build it with the file, the problem, and the remedy so that every message has all three.
    """

    def __init__(self, path: str | Path | None, problem: str, remedy: str = "") -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        self.remedy = remedy
        where = f"{self.path}: " if self.path is not None else ""
        text = f"{where}{problem}"
        if remedy:
            text += f" — {remedy}"
        super().__init__(text)


class ConfigError(MapReviewError):
    """A configuration file or option is invalid."""


class SolverError(MapReviewError):
    """The optimizer failed (ill-posed graph, indeterminate system, diverged)."""


class ExportError(MapReviewError):
    """An export cannot be written (unknown format, unwritable path, nothing to export)."""


class ReviewError(MapReviewError):
    """A review database or decision is invalid (unknown loop closure, foreign database)."""


class ServerError(MapReviewError):
    """The review server cannot start as asked (port in use, unsafe binding) or refuses a path."""


class BatchError(MapReviewError):
    """A campaign cannot run as asked (no logs found, the Dask scheduler cannot be reached)."""
