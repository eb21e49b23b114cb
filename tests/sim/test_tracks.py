"""Route files: every track loads, has >= 16 routes in its length class, and bad files fail clearly."""

from pathlib import Path

import pytest

from tokenbench.sim.instructions import navigation_kinds
from tokenbench.sim.tracks import (
    LENGTH_CLASSES,
    ROUTES_DIR,
    TRACKS,
    TrackError,
    load_track,
    parse_track_file,
    select_routes,
)


@pytest.mark.parametrize("track", TRACKS)
def test_track_loads_with_length_class(track):
    routes = load_track(track)
    assert len(routes) >= 16
    lo, hi = LENGTH_CLASSES[track]
    for r in routes:
        assert lo <= r.length_m <= hi, r.id
        assert r.instructions[0].at_m == 0.0
        assert all(e.kind in navigation_kinds() for e in r.instructions)
    assert len({r.id for r in routes}) == len(routes)


def test_tracks_cover_the_scenarios_and_use_distinct_seeds():
    routes = [r for t in TRACKS for r in load_track(t)]
    assert len({r.seed for r in routes}) == len(routes)
    pairs = {(r.scenario, r.destination) for r in routes}
    for dest in ("left", "straight", "right"):
        assert ("intersection", dest) in pairs
    for dest in ("exit_1", "exit_2", "exit_3"):
        assert ("roundabout", dest) in pairs
    assert ("freeway", "exit") in pairs
    assert any(r.params.get("start_lane") == "ramp" for r in routes)  # merges
    long_kinds = {e.kind for r in load_track("long") for e in r.instructions}
    assert {"merge", "change_lane_left", "change_lane_right", "take_exit"} <= long_kinds


def test_unknown_track_and_route_id():
    with pytest.raises(TrackError, match="unknown track 'medium'"):
        load_track("medium")
    with pytest.raises(TrackError, match=r"unknown route id\(s\) \['t99'\]"):
        select_routes(load_track("tiny"), ["t01", "t99"], "tiny")
    assert [r.id for r in select_routes(load_track("tiny"), ["t02", "t01"], "tiny")] == ["t01", "t02"]


GOOD_ROUTE = '''
[[routes]]
id = "x1"
scenario = "intersection"
destination = "left"
seed = 7
params = { approach_m = 40.0, exit_run_m = 30.0 }
instructions = [ { kind = "turn_left", at_m = 0 } ]
'''


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


def test_a_minimal_file_parses(tmp_path):
    routes = parse_track_file(write(tmp_path, 'format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE), "tiny")
    assert routes[0].id == "x1" and routes[0].length_m == pytest.approx(90.42, abs=0.1)


@pytest.mark.parametrize("text, message", [
    ('format_version = 2\ntrack = "tiny"\n' + GOOD_ROUTE, "format_version must be 1"),
    ('format_version = 1\ntrack = "tiny"\n[[routes\n', "not valid TOML"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('seed = 7', 'seed = 7\ncolour = "red"'),
     "route 'x1': unknown keys"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('"turn_left"', '"fly"'),
     "'fly' is not a navigation class"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('"left"', '"up"'),
     "destination must be one of"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('turn_left', 'turn_right'),
     "needs a 'turn_left' instruction"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('approach_m = 40.0', 'approach_m = 140.0'),
     "outside the tiny class"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('approach_m', 'aproach_m'),
     "unknown intersection params"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE + GOOD_ROUTE.replace("seed = 7", "seed = 8"),
     "duplicate route ids"),
    ('format_version = 1\ntrack = "tiny"\n' + GOOD_ROUTE.replace('at_m = 0', 'at_m = 5'),
     "first instruction must be at 0 m"),
])
def test_malformed_files_name_the_file_and_route(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(TrackError, match=message) as err:
        parse_track_file(path, "tiny")
    assert str(path) in str(err.value)


def test_shipped_files_carry_a_format_version():
    for track in TRACKS:
        assert "format_version = 1" in (ROUTES_DIR / f"{track}.toml").read_text()
