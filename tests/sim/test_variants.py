"""Maneuver variants: the same junctions driven to the other exits (training data only)."""

import pytest

from tokenbench.sim.collect import CollectConfig, episode_plan
from tokenbench.sim.scenarios import get_scenario
from tokenbench.sim.tracks import TRACKS, load_track
from tokenbench.sim.variants import maneuver_variants


@pytest.mark.parametrize("track", TRACKS)
def test_every_junction_route_gets_each_other_destination(track):
    routes = {r.id: r for r in load_track(track)}
    variants = maneuver_variants(track)
    all_seeds = {r.seed for t in TRACKS for r in load_track(t)}
    assert len({v.id for v in variants}) == len(variants)
    assert not {v.id for v in variants} & set(routes)
    assert not {v.seed for v in variants} & all_seeds and len({v.seed for v in variants}) == len(variants)
    for route in routes.values():
        kinds = get_scenario(route.scenario).maneuver_kinds
        mine = [v for v in variants if v.id.split("~")[0] == route.id]
        if not kinds:
            assert route.scenario == "freeway" and not mine
            continue
        assert sorted(v.destination for v in mine) == sorted(d for d in kinds if d != route.destination)
        own = [e.kind for e in route.instructions]
        for v in mine:
            assert v.params == route.params and v.scenario == route.scenario and v.track == track
            told = [e.kind for e in v.instructions]
            # the same instruction sequence with the maneuver's kind swapped, nothing else
            assert told == [kinds[v.destination] if k == kinds[route.destination] else k for k in own]
            assert kinds[route.destination] not in told


def test_variant_collections_hash_apart_and_keep_the_track_hash():
    track = CollectConfig(track="tiny", seed=100, noise=0.05)
    variants = CollectConfig(track="tiny", seed=100, noise=0.05, routes="variants")
    assert "routes" not in track.to_dict()  # collections made before variants existed keep their hash
    assert variants.to_dict()["routes"] == "variants" and variants.to_dict() != track.to_dict()
    plan = episode_plan(variants, 3)
    assert [eid for eid, _, _ in plan][0] == "variants-tiny-00000-t01~straight-s100"
    # variant ids sort after every track collection's ids (the held-out split of those never moves)
    assert all(eid > "tiny-99999" for eid, _, _ in episode_plan(variants, 30))
    with pytest.raises(ValueError, match="unknown route set"):
        CollectConfig(track="tiny", routes="train")
