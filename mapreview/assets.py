"""The browser's and the report's assets: the top-level ``static/`` folder.

``static/`` sits beside ``mapreview/`` in the source tree and installs as ``mapreview/static/``
(``pyproject.toml`` maps the package ``mapreview.static`` to it), so one loader serves a
checkout and an installed wheel. Read the assets with :func:`read_asset`, never by path.
"""

from __future__ import annotations

from importlib import resources
from importlib.abc import Traversable
from pathlib import Path

#: the source checkout's copy, used when the package is imported from the tree itself
_SOURCE = Path(__file__).resolve().parent.parent / "static"


def asset_root() -> Traversable:
    """The folder of assets: ``mapreview/static`` when installed, ``static/`` in a checkout."""
    packaged = resources.files("mapreview") / "static"
    return packaged if packaged.is_dir() else _SOURCE


def asset_names() -> list[str]:
    """Every asset's file name, sorted."""
    return sorted(p.name for p in asset_root().iterdir() if p.is_file() and not p.name.startswith("."))


def read_asset(name: str) -> str:
    """The text of the asset ``name`` (for example ``"report.html"``)."""
    return asset_root().joinpath(name).read_text(encoding="utf-8")
