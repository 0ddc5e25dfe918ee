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


# ---- the strict config: types, ranges and choices checked at load, one line per problem ------

ISSUE_CASES = [
    ({"backend": {"window_s": "ten"}}, "backend.window_s", "valid number"),
    ({"backend": {"robust": "gncc"}}, "backend.robust", "'gnc', 'pcm' or 'none'"),
    ({"frontend": {"min_points": "four"}}, "frontend.min_points", "valid integer"),
    ({"maps": {"voxel_m": [1, 2]}}, "maps.voxel_m", "valid number"),
    ({"frontend": {"keyframe_every": 0}}, "frontend.keyframe_every", "greater than or equal to 1"),
    ({"frontend": {"keyframe_every": -1}}, "frontend.keyframe_every", "greater than or equal to 1"),
    ({"frontend": {"keyframe_every": 2.5}}, "frontend.keyframe_every", "valid integer"),
    ({"maps": {"voxel_m": -0.05}}, "maps.voxel_m", "greater than or equal to 0.001"),
    ({"maps": {"voxel_m": float("nan")}}, "maps.voxel_m", "finite"),
    ({"backend": {"window_s": float("nan")}}, "backend.window_s", "finite"),
    ({"backend": {"window_s": -10}}, "backend.window_s", "greater than 0"),
    ({"frontend": {"gate_m": float("nan")}}, "frontend.gate_m", "finite"),
    ({"maps": {"grid_resolution_m": float("inf")}}, "maps.grid_resolution_m", "finite"),
    ({"frontend": {"max_range_m": -30.0}}, "frontend.max_range_m", "greater than 0"),
    ({"backend": {"loop_min_inliers": -3}}, "backend.loop_min_inliers", "greater than or equal to 2"),
    ({"maps": {"outlier_radius_m": -0.3}}, "maps.outlier_radius_m", "greater than 0"),
    ({"frontend": {"use_imu_heading": "no"}}, "frontend.use_imu_heading", "valid boolean"),
    ({"sim": {"area_m": [60.0]}}, "sim.area_m", "at least 2 items"),
    ({"sim": {"tree_radius_m": [0.05, "big"]}}, "sim.tree_radius_m[1]", "valid number"),
    ({"web": {"port": 70000}}, "web.port", "less than or equal to 65535"),
    ({"logs": {"echo": "middle"}}, "logs.echo", "'first', 'strongest' or 'last'"),
    ({"frontend": {"min_range_m": 40.0}}, "frontend.min_range_m", "below frontend.max_range_m"),
    ({"sim": {"compression": "bz2"}}, "sim.compression", "'zstd', 'lz4' or 'none'"),
    ({"maps": {"geo_origin_lat_lon": [91.0, 8.0]}}, "maps.geo_origin_lat_lon", "|lat| <= 90"),
    ({"backend": 3}, "backend", "mapping of options"),
]


@pytest.mark.parametrize("data,key,words", ISSUE_CASES, ids=[c[1] + ":" + c[2][:12] for c in ISSUE_CASES])
def test_bad_values_are_one_line_naming_the_key(data, key, words):
    with pytest.raises(ConfigError) as err:
        Config.from_dict(data, source="c.yaml")
    text = str(err.value)
    assert text.startswith("c.yaml: ") and key in text and words in text and "\n" not in text


def test_several_problems_in_one_line():
    with pytest.raises(ConfigError) as err:
        Config.from_dict({"backend": {"window_s": "ten", "robust": "gncc"}})
    text = str(err.value)
    assert "backend.window_s" in text and "backend.robust" in text and "\n" not in text


def test_unknown_keys_get_the_nearest_name():
    with pytest.raises(ConfigError, match=r"backend.windw_s: unknown option \(did you mean window_s\?\)"):
        Config.from_dict({"backend": {"windw_s": 5.0}})
    with pytest.raises(ConfigError, match=r"did you mean frontend\?"):
        Config.from_dict({"fronted": {}})


def test_yaml_values_load_as_their_types(tmp_path):
    (tmp_path / "c.yaml").write_text(
        "backend:\n  window_s: 10\n  robust: pcm\nfrontend:\n  use_imu_heading: false\n"
        "maps:\n  geo_origin_lat_lon: [47.4, 8.5]\n"
    )
    c = Config.load(tmp_path / "c.yaml")
    assert c.backend.window_s == 10.0 and isinstance(c.backend.window_s, float)
    assert c.backend.robust == "pcm" and c.frontend.use_imu_heading is False
    assert c.maps.geo_origin_lat_lon == [47.4, 8.5]
    # an integer where a number is wanted digests like the number: the cache is not split
    assert Config.from_dict({"backend": {"window_s": 10}}).digest() == Config().digest()
    assert Config.from_dict(Config().to_dict()).digest() == Config().digest()
    (tmp_path / "yes.yaml").write_text("frontend:\n  use_imu_heading: 'no'\n")
    with pytest.raises(ConfigError, match="frontend.use_imu_heading"):
        Config.load(tmp_path / "yes.yaml")


def test_overrides_and_code_built_configs_are_checked():
    with pytest.raises(ConfigError, match="backend.window_s"):
        Config().with_overrides("backend", window_s=-10)
    with pytest.raises(ConfigError, match="logs.echo"):
        Config().with_overrides("logs", echo="loudest")
    with pytest.raises(ConfigError, match="unknown section"):
        Config().with_overrides("backnd", window_s=1.0)
    # sections built in code are plain dataclasses; checked() applies the same rules
    import dataclasses

    from mapreview.config import BackendConfig

    edited = dataclasses.replace(Config(), backend=BackendConfig(window_batch=0))
    with pytest.raises(ConfigError, match="backend.window_batch"):
        edited.checked()
    assert Config().checked() == Config()


def test_alias_bomb_and_special_files_are_refused(tmp_path):
    levels = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for prev, name in zip("abcdefg", "bcdefgh", strict=True):
        levels.append(f"{name}: &{name} [{', '.join(['*' + prev] * 9)}]")
    (tmp_path / "bomb.yaml").write_text("\n".join(levels) + "\nmaps:\n  voxel_m: *h\n")
    with pytest.raises(ConfigError) as err:
        Config.load(tmp_path / "bomb.yaml")
    assert "maps.voxel_m" in str(err.value) and len(str(err.value)) < 1000  # 9^8 items not printed
    with pytest.raises(ConfigError, match="not a regular file"):
        Config.load(tmp_path)
    (tmp_path / "big.yaml").write_text("# padding\n" * 200_000)
    with pytest.raises(ConfigError, match="larger than"):
        Config.load(tmp_path / "big.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping of sections"):
        Config.load(tmp_path / "list.yaml")
