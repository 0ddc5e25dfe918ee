"""Shared fixtures: where the real logs and the sample logs are."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the real logs live beside the project (../shared/data/real), or where MAPREVIEW_REAL_DATA says
REAL_DATA = Path(os.environ.get("MAPREVIEW_REAL_DATA") or ROOT.parent / "shared" / "data" / "real")
SAMPLE_LOGS = ROOT / "sample_logs"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of real recorded logs (see its README); skips when it is absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real logs not found at {REAL_DATA} (they live beside the project, not in it)")
    return REAL_DATA


@pytest.fixture(scope="session")
def sample_logs() -> Path:
    return SAMPLE_LOGS
