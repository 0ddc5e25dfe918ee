"""The configuration: defaults, files, overrides, errors that name the key."""

from __future__ import annotations

import pytest

from mapreview.config import Config
from mapreview.errors import ConfigError


def test_yaml_round_trip_and_digest(tmp_path):
    c = Config().with_overrides("backend", window_s=5.0)
    c.dump(tmp_path / "c.yaml")
    back = Config.load(tmp_path / "c.yaml")
    assert back == c
    assert back.digest() == c.digest()
    assert back.digest("logs") == Config().digest("logs")
    assert back.digest("backend") != Config().digest("backend")


def test_toml_file(tmp_path):
    (tmp_path / "c.toml").write_text('[logs]\nscan_topic = "/front/scan"\n')
    assert Config.load(tmp_path / "c.toml").logs.scan_topic == "/front/scan"


def test_unknown_keys_are_named(tmp_path):
    (tmp_path / "bad.yaml").write_text("logs:\n  scan_topik: /scan\n")
    with pytest.raises(ConfigError, match="scan_topik"):
        Config.load(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="unknown option"):
        Config().with_overrides("logs", nope=1)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        Config.load(tmp_path / "absent.yaml")
    (tmp_path / "broken.yaml").write_text("logs: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid"):
        Config.load(tmp_path / "broken.yaml")
