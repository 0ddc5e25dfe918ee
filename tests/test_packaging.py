"""The wheel: every module and every asset of the top-level ``static/`` is inside it, and the
report renders from an installed copy (not the source tree)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NO_NETWORK = ("Could not find a version", "No matching distribution", "Failed to establish", "Network is unreachable")


def _can_build_offline() -> bool:
    """setuptools builds a wheel without isolation when it ships bdist_wheel or `wheel` is there."""
    try:
        import setuptools
        from packaging.version import Version
    except ImportError:
        return False
    if Version(setuptools.__version__) >= Version("70.1"):
        return True
    try:
        import wheel  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # A copy of what the wheel is built from, so setuptools' build/ stays out of the checkout.
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for name in ("mapreview", "static"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(out)]
    if _can_build_offline():
        cmd.append("--no-build-isolation")
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if run.returncode != 0 and any(s in run.stderr for s in NO_NETWORK):
        pytest.skip(f"building the wheel needs setuptools' build requirements from the index: {run.stderr[-300:]}")
    assert run.returncode == 0, run.stderr
    (whl,) = out.glob("mapreview-*.whl")
    return whl


def test_the_wheel_holds_every_module_and_every_asset(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assets = sorted(p.name for p in (ROOT / "static").iterdir() if p.is_file())
    assert {"report.html", "report.css"} <= set(assets)
    for name in assets:
        assert f"mapreview/static/{name}" in names
    modules = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "mapreview").rglob("*.py"))
    missing = [m for m in modules if m not in names]
    assert not missing, f"modules left out of the wheel (add their package to pyproject.toml): {missing}"
    assert "mapreview/py.typed" in names


RENDER = r"""
import json, sys, tempfile
from pathlib import Path
import mapreview
from mapreview.assets import asset_names, asset_root, read_asset
from mapreview.config import SimConfig
from mapreview.logs import open_flight
from mapreview.maps.report import render_report
from mapreview.sim import simulate

out = Path(tempfile.mkdtemp())
simulate(SimConfig(duration_s=16.0, laser_beams=181), out / "a.mcap")
html = render_report(flight=open_flight(out / "a.mcap"), maps={}, quality={})
print(json.dumps({
    "package": mapreview.__file__,
    "root": str(asset_root()),
    "assets": {n: read_asset(n) for n in asset_names()},
    "html": html,
}))
"""


def test_the_report_renders_from_an_installed_wheel(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        check=True, capture_output=True, timeout=120,
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    run = subprocess.run([sys.executable, "-c", RENDER], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert Path(got["package"]).is_relative_to(site)  # the installed copy, not the checkout
    assert Path(got["root"]) == site / "mapreview" / "static"
    # every asset read through the loader equals the source tree's file
    assert got["assets"] == {p.name: p.read_text(encoding="utf-8") for p in (ROOT / "static").iterdir() if p.is_file()}
    html = got["html"]
    assert html.startswith("<!DOCTYPE html>") and "a.mcap" in html
    assert "$" not in html.split("<style>")[0]  # the template's placeholders are all filled
    css_rule = (ROOT / "static" / "report.css").read_text(encoding="utf-8").splitlines()[0]
    assert css_rule in html  # the style sheet is embedded
