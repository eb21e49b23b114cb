"""Maneuver variants of a track's routes: the same map and start, every *other* destination.

    maneuver_variants("tiny") -> [Route "t01~straight", Route "t01~right", Route "t02~left", ...]

Why: on a track's own routes each junction is approached with one destination only, so a policy trained
on them can tell from how the junction looks (its arm lengths, the route's params) where that route
turns, and never needs to read the instruction (docs/model.md, "Recipe history"). A variant drives the
same approach to another exit, told so by the instruction, so that in training data the scene no longer
determines the maneuver; the text does. Variants are training data only: evaluation always drives the
track's own routes (tokenbench.sim.tracks).

A variant exists for the routes of scenarios whose destinations differ in one navigation instruction
(`Scenario.maneuver_kinds`: intersection turn_left / go_straight / turn_right, roundabout exits 1-3);
freeway routes have none. Variant j of a route: destination replaced, every instruction of the old
destination's kind replaced by the new one's (same place in the route), id "<id>~<destination>", base
traffic seed `10 * seed + j + 1` (distinct from every track seed and from each other), validated and
planned like any route; its length may fall outside the track's class (a right turn is shorter).
"""

from __future__ import annotations

import copy
import tomllib
from functools import lru_cache

from .route import Route
from .scenarios import get_scenario
from .tracks import parse_route, track_file


def variant_tables(raw: dict) -> list[dict]:
    """The route tables of one route's variants (empty when its scenario has no maneuver kinds)."""
    kinds = get_scenario(str(raw["scenario"])).maneuver_kinds
    own = raw["destination"]
    if own not in kinds:
        return []
    out = []
    for j, dest in enumerate(d for d in kinds if d != own):
        table = copy.deepcopy(raw)
        table["id"] = f"{raw['id']}~{dest}"
        table["destination"] = dest
        table["seed"] = 10 * int(raw["seed"]) + j + 1
        table["description"] = f"variant of {raw['id']}: {dest} instead of {own}"
        for event in table["instructions"]:
            if event["kind"] == kinds[own]:
                event["kind"] = kinds[dest]
        out.append(table)
    return out


@lru_cache(maxsize=8)
def _variants(track: str) -> tuple[Route, ...]:
    path = track_file(track)
    raw_routes = tomllib.loads(path.read_text())["routes"]
    where = f"{path} (maneuver variants)"
    return tuple(parse_route(t, track, where, check_length=False) for r in raw_routes
                 for t in variant_tables(r))


def maneuver_variants(track: str) -> list[Route]:
    """Every maneuver variant of the track's routes, in route-file order (see the module docstring)."""
    return list(_variants(track))
