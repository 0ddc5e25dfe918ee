"""The review server survives logs it cannot read and keeps serving."""

from __future__ import annotations

import urllib.request

from mapreview.config import Config
from mapreview.web.app import ReviewApp


def test_corrupt_log_does_not_kill_the_server(real_data, tmp_path):
    bad = real_data / "bad_scan_tools_demo_corrupt_index.bag"
    app = ReviewApp([bad], Config().with_overrides("web", port=0), out_dir=tmp_path / "out").start()
    try:
        assert not app.wait_ready(120)
        assert app.state == "error"
        assert bad.name in app.error
        page = app.status_text
        assert "Cannot review this log" in page and bad.name in page
        with urllib.request.urlopen(app.url, timeout=10) as resp:  # still serving
            assert resp.status == 200
        # A readable log opened afterwards from the same server is processed normally.
        app.open([real_data / "datmo_intersection.bag"])
        assert app.wait_ready(300), app.error
        assert app.session is not None and app.session.solution is not None
        assert "Reviewing" in app.status_text
        # its review lives in its own folder, not in the first log's
        assert app.store.path == tmp_path / "datmo_intersection" / "review.sqlite"
        assert not (tmp_path / "out" / "review.sqlite").exists()
    finally:
        app.stop()


def test_missing_log_is_reported(tmp_path):
    app = ReviewApp([tmp_path / "nope.mcap"], Config().with_overrides("web", port=0), out_dir=tmp_path / "out").start()
    try:
        assert not app.wait_ready(60)
        assert "nope.mcap" in app.error
    finally:
        app.stop()
