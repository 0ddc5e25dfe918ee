"""On a simulated forest log run through the whole pipeline, the global map is more consistent
than the front-end's by every quality figure, and its tree inventory matches the true trees."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapreview.config import Config
from mapreview.maps import build_layers

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def layers(tmp_path_factory) -> dict:
    from mapreview.pipeline import run
    from mapreview.sim import simulate

    tmp: Path = tmp_path_factory.mktemp("forest")
    config = Config().with_overrides("sim", duration_s=60.0, seed=1)
    simulate(config.sim, tmp / "forest.mcap")
    res = run([tmp / "forest.mcap"], config, use_cache=False, cache_dir=tmp / "cache")
    return {k: build_layers(res.flight, res.frontend, res.graph, res.solutions[k], config.maps, trajectory=k) for k in ("frontend", "global")}


def test_global_map_beats_the_frontend_map(layers: dict) -> None:
    front, glob = layers["frontend"].quality, layers["global"].quality
    for key in ("contour_spread_m", "revisit_nn_m", "point_entropy_bits"):
        assert glob[key] < front[key], key
    # a well-tracked flight has few ghost stems to remove (the rest are branch clusters that
    # touch their stem) and a small margin in grid cells
    for key in ("duplicate_stems", "hit_cells"):
        assert glob[key] <= front[key], key
    assert glob["trees_measured"] >= 0.9 * glob["trees"]


def test_inventory_matches_the_true_trees(layers: dict) -> None:
    glob, front = layers["global"].truth["trees"], layers["frontend"].truth["trees"]
    assert glob["detected"] >= 0.5 * glob["true"]  # some trees are never in view of the path
    assert glob["matched"] >= 0.75 * glob["mapped"]  # the rest are branch clusters and bushes
    assert glob["position_rmse_m"] < 0.05
    assert glob["diameter_mae_m"] < 0.02 and abs(glob["diameter_bias_m"]) < 0.01
    assert glob["position_rmse_m"] < front["position_rmse_m"]
