"""Which routes a `--routes-per-track K` run drives: K spread over the route file, the same for everyone."""

import pytest

from tokenbench.run.grid import PROFILE_DEFAULTS, RunConfig, spread_route_indices
from tokenbench.sim.tracks import load_track


@pytest.mark.parametrize("n, k, expected", [(16, 1, [0]), (16, 2, [0, 15]), (16, 4, [0, 5, 10, 15]),
                                             (5, 5, [0, 1, 2, 3, 4]), (3, 2, [0, 2])])
def test_spread_indices(n, k, expected):
    assert spread_route_indices(n, k) == expected


@pytest.mark.parametrize("k", [0, 17])
def test_spread_refuses_impossible_subsets(k):
    with pytest.raises(ValueError, match=f"cannot pick {k} of 16"):
        spread_route_indices(16, k)


def test_default_subset_covers_every_scenario_kind_of_its_track():
    defaults = PROFILE_DEFAULTS["default"]
    for track in defaults.tracks:
        routes = load_track(track)
        picked = [routes[i] for i in spread_route_indices(len(routes), defaults.routes_per_track)]
        assert {r.scenario for r in picked} == {r.scenario for r in routes}


def _config(routes_per_track):
    return RunConfig(reducers=("all",), budgets=(120,), tracks=("long",), runs=1, seed=0, profile="default",
                     protocol="finetune", device="cpu", routes_per_track=routes_per_track, cost_threads=1,
                     evaluator="tokenbench", total_tokens=600)


def test_the_selection_rule_is_part_of_a_subset_run_identity():
    assert _config(4).identity()["route_selection"] == "spread"
    assert "route_selection" not in _config(None).identity()  # every route: no rule to record
