"""Tracks: LangAuto-like route sets read from versioned TOML files shipped in `sim/routes/`.

Three tracks, as LangAuto's: `tiny` (routes < 150 m), `short` (150-500 m), `long` (> 500 m), with
the length measured along the route's planned lane chain (`RoutePath.length`); the loader checks each
route's length class. A route file:

    format_version = 1
    track = "tiny"
    [[routes]]
    id = "t01"                       # unique in the track
    scenario = "intersection"        # freeway | intersection | roundabout
    destination = "left"             # scenario-specific (see the scenario modules)
    seed = 1101                      # base traffic seed
    description = "..."              # optional
    params = { approach_m = 40.0 }   # scenario parameters (dataclass fields)
    instructions = [                 # navigator events, in route order
      { kind = "turn_left", at_m = 0 },
      { kind = "follow_road", ref = "junction_exit", offset_m = 5 },
    ]

An instruction gives `at_m` (metres of route progress) or `ref` + `offset_m` (relative to a maneuver
point of the route: "junction", "junction_exit", "exit", "merge"); lane changes need `at_m`. The
first instruction must be at 0 m. Any problem raises `TrackError` naming the file and route id.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any

from .instructions import load_bank
from .route import InstructionEvent, Route

ROUTES_DIR = Path(__file__).parent / "routes"
FORMAT_VERSION = 1
TRACKS = ("tiny", "short", "long")
LENGTH_CLASSES = {"tiny": (0.0, 150.0), "short": (150.0, 500.0), "long": (500.0, float("inf"))}
_ROUTE_KEYS = {"id", "scenario", "destination", "seed", "description", "params", "instructions"}
_EVENT_KEYS = {"kind", "at_m", "ref", "offset_m"}


class TrackError(ValueError):
    """Unknown track or route, or a malformed route file; the message names the file / id."""


def track_file(name: str) -> Path:
    if name not in TRACKS:
        raise TrackError(f"unknown track {name!r} (choose from {', '.join(TRACKS)})")
    return ROUTES_DIR / f"{name}.toml"


def _events(raw: Any, where: str) -> list[dict[str, Any]]:
    if not isinstance(raw, list) or not raw:
        raise TrackError(f"{where}: 'instructions' must be a non-empty list")
    bank = load_bank()
    out = []
    for k, e in enumerate(raw):
        if not isinstance(e, dict):
            raise TrackError(f"{where}: instruction {k} must be a table")
        extra = sorted(set(e) - _EVENT_KEYS)
        if extra:
            raise TrackError(f"{where}: instruction {k} has unknown keys {extra}")
        kind = e.get("kind")
        if kind not in bank or bank[kind].group != "navigation":
            raise TrackError(f"{where}: instruction {k}: {kind!r} is not a navigation class of the bank")
        if ("at_m" in e) == ("ref" in e):
            raise TrackError(f"{where}: instruction {k} ({kind}) needs exactly one of at_m or ref")
        if kind in ("change_lane_left", "change_lane_right") and "at_m" not in e:
            raise TrackError(f"{where}: instruction {k} ({kind}): lane changes need at_m")
        out.append(dict(e))
    return out


def _resolve(events: list[dict[str, Any]], maneuvers: dict[str, float], where: str
             ) -> tuple[InstructionEvent, ...]:
    resolved = []
    for e in events:
        if "at_m" in e:
            at = float(e["at_m"])
        else:
            if e["ref"] not in maneuvers:
                raise TrackError(f"{where}: instruction {e['kind']}: this route has no {e['ref']!r} point "
                                 f"(it has {sorted(maneuvers)})")
            at = float(maneuvers[e["ref"]]) + float(e.get("offset_m", 0.0))
        if at < 0:
            raise TrackError(f"{where}: instruction {e['kind']} resolves to {at:.1f} m, before the start")
        resolved.append(InstructionEvent(kind=e["kind"], at_m=round(at, 3)))
    if min(r.at_m for r in resolved) != 0.0:
        raise TrackError(f"{where}: the first instruction must be at 0 m")
    return tuple(sorted(resolved, key=lambda r: r.at_m))


def parse_route(raw: dict[str, Any], track: str, where_file: str, check_length: bool = True) -> Route:
    """Build, plan and validate one route table (its length is measured on the planned path and, with
    check_length, checked against the track's length class)."""
    from .world import planned_route

    rid = raw.get("id")
    where = f"{where_file}: route {rid!r}"
    if not isinstance(rid, str) or not rid:
        raise TrackError(f"{where_file}: every route needs a string 'id'")
    extra = sorted(set(raw) - _ROUTE_KEYS)
    if extra:
        raise TrackError(f"{where}: unknown keys {extra}")
    for key in ("scenario", "destination", "seed", "instructions"):
        if key not in raw:
            raise TrackError(f"{where}: missing {key!r}")
    if not isinstance(raw["seed"], int) or raw["seed"] < 0:
        raise TrackError(f"{where}: seed must be a non-negative integer")
    params = raw.get("params", {})
    if not isinstance(params, dict):
        raise TrackError(f"{where}: params must be a table")
    events = _events(raw["instructions"], where)
    # Plan with the lane-change events (they need at_m) to find the maneuver points, then resolve.
    draft = tuple(InstructionEvent(kind=e["kind"], at_m=float(e.get("at_m", 0.0))) for e in events)
    route = Route(id=rid, track=track, scenario=str(raw["scenario"]), destination=str(raw["destination"]),
                  instructions=draft, seed=int(raw["seed"]), length_m=0.0, params=dict(params),
                  description=str(raw.get("description", "")))
    try:
        planned = planned_route(route)
    except ValueError as err:
        raise TrackError(f"{where}: {err}") from err
    instructions = _resolve(events, planned.plan.maneuvers, where)
    length = round(planned.plan.path.route_length, 2)
    lo, hi = LENGTH_CLASSES[track]
    if check_length and not lo <= length < hi and not (track == "short" and length == hi):
        raise TrackError(f"{where}: length {length:.1f} m is outside the {track} class [{lo}, {hi}) m")
    return Route(id=rid, track=track, scenario=route.scenario, destination=route.destination,
                 instructions=instructions, seed=route.seed, length_m=length, params=route.params,
                 description=route.description)


def parse_track_file(path: Path, track: str | None = None) -> list[Route]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as err:
        raise TrackError(f"{path}: cannot read the route file ({err})") from err
    except tomllib.TOMLDecodeError as err:
        raise TrackError(f"{path}: not valid TOML ({err})") from err
    if data.get("format_version") != FORMAT_VERSION:
        raise TrackError(f"{path}: format_version must be {FORMAT_VERSION}, "
                         f"got {data.get('format_version')!r}")
    name = data.get("track")
    if name not in TRACKS or (track is not None and name != track):
        raise TrackError(f"{path}: 'track' must be {track or 'one of ' + ', '.join(TRACKS)!r}, got {name!r}")
    raw_routes = data.get("routes")
    if not isinstance(raw_routes, list) or not raw_routes:
        raise TrackError(f"{path}: no [[routes]]")
    routes = [parse_route(r, name, str(path)) for r in raw_routes]
    ids = [r.id for r in routes]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise TrackError(f"{path}: duplicate route ids {dupes}")
    return routes


@lru_cache(maxsize=8)
def _load(name: str) -> tuple[Route, ...]:
    return tuple(parse_track_file(track_file(name), name))


def load_track(name: str) -> list[Route]:
    """The routes of a shipped track, in file order."""
    return list(_load(name))


def select_routes(routes: list[Route], ids: Iterable[str] | None, track: str = "") -> list[Route]:
    """Routes with the given ids, in track order; an unknown id raises TrackError naming it."""
    if ids is None:
        return list(routes)
    wanted = [i.strip() for i in ids if i.strip()]
    known = {r.id for r in routes}
    unknown = [i for i in wanted if i not in known]
    if unknown:
        raise TrackError(f"unknown route id(s) {unknown} in track {track!r} "
                         f"(known: {', '.join(sorted(known))})")
    if not wanted:
        raise TrackError("no route ids given")
    return [r for r in routes if r.id in set(wanted)]
