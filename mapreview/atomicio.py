"""Atomic file replacement for every product of an output folder.

A writer writes to a temporary name beside the final one (same folder, so the rename cannot
cross file systems; same suffix, because Open3D and OpenCV choose the format by it) and
:func:`atomic_path` renames it over the final name with ``os.replace`` once it is complete.
So a final name holds either the previous complete file or the new complete file, never a
part of one, whenever the process dies; and a symlink already standing at the final name is
replaced, never written through. Temporary names start with a dot and hold ``.part-``;
:func:`remove_leftovers` clears those of a killed run.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PART = ".part-"


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on success it is flushed to
    disk and renamed onto ``path``; on an exception it is removed and ``path`` is untouched."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}{PART}{os.getpid()}-{secrets.token_hex(3)}{path.suffix}")
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """``Path.write_text``, atomically (see :func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_leftovers(folder: str | Path) -> list[Path]:
    """Remove the temporary files that killed writers left in ``folder`` (those of live
    processes stay); returns them."""
    removed = []
    for p in Path(folder).glob(f".*{PART}*"):
        pid = p.name.split(PART, 1)[1].split("-", 1)[0]
        if p.is_file() and not p.is_symlink() and pid.isdigit() and not _alive(int(pid)):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def unlink(path: str | Path) -> None:
    """Remove ``path`` (a file or a symlink, never a symlink's target) if it is there."""
    Path(path).unlink(missing_ok=True)
