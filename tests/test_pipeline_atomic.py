"""Output folders are written atomically: a kill while writing leaves every final name either
absent or complete and no report.json (the completion marker); symlinks already in the folder
are replaced, never written through."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mapreview import atomicio

ROOT = Path(__file__).resolve().parents[1]

# `mapreview process` in a child that SIGKILLs itself just before the Nth rename into the
# output folder: N-1 products are in place, the Nth is complete under its temporary name.
KILLER = """
import os, signal, sys
from pathlib import Path
out, n = Path(sys.argv[2]).resolve(), int(sys.argv[3])
real, count = os.replace, [0]
def replace(src, dst, *a, **k):
    if Path(dst).parent.resolve() == out:
        count[0] += 1
        if count[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
from mapreview.cli import main
sys.exit(main(["process", sys.argv[1], "--out", str(out)]))
"""


def test_atomic_path_keeps_the_old_file_on_error_and_replaces_symlinks(tmp_path):
    final = tmp_path / "trees.csv"
    final.write_text("old complete file\n")
    with pytest.raises(RuntimeError), atomicio.atomic_path(final) as tmp:
        tmp.write_text("half of the new")
        raise RuntimeError("disk full")
    assert final.read_text() == "old complete file\n"
    assert list(tmp_path.iterdir()) == [final]  # no temporary left
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours\n")
    link = tmp_path / "report.json"
    link.symlink_to(victim)
    atomicio.write_text(link, "{}")
    assert not link.is_symlink() and link.read_text() == "{}"
    assert victim.read_text() == "not yours\n"


def test_kill_during_writing_leaves_no_partial_file_and_no_marker(sample_logs, tmp_path):
    log = sample_logs / "forest_loop.mcap"
    if not log.exists():
        pytest.skip(f"sample log {log} is missing")
    out = tmp_path / "out"
    out.mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    victims = {name: outside / name for name in ("report.json", "trees.csv", "config.yaml")}
    for name, victim in victims.items():
        victim.write_text(f"{name} outside the output folder\n")
        (out / name).symlink_to(victim)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.run([sys.executable, "-c", KILLER, str(log), str(out), "4"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
    assert not (out / "report.json").exists() and not (out / "report.json").is_symlink()
    parts = [p for p in out.iterdir() if atomicio.PART in p.name]
    assert len(parts) == 1 and parts[0].name.startswith(".")  # the product being renamed
    after_kill = {p.name: p.stat().st_size for p in out.iterdir() if p.is_file() and not p.is_symlink() and atomicio.PART not in p.name}
    assert len(after_kill) == 3, sorted(after_kill)
    for victim in victims.values():
        assert victim.read_text().endswith("outside the output folder\n")

    # A complete run in the same folder: every product, the marker last, no leftovers, and
    # the files of the killed run were whole (same size as the complete run's).
    done = subprocess.run([sys.executable, "-m", "mapreview.cli", "process", str(log), "--out", str(out)], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["logs"]
    assert not [p for p in out.iterdir() if atomicio.PART in p.name]
    for name, size in after_kill.items():
        assert (out / name).stat().st_size == size, name
    assert (out / "report.json").stat().st_mtime_ns >= max(p.stat().st_mtime_ns for p in out.iterdir() if p.is_file())
    for name, victim in victims.items():
        assert not (out / name).is_symlink()
        assert victim.read_text() == f"{name} outside the output folder\n"
