"""Scenario registry: name -> `Scenario` (how to build the map, the env and a route's path)."""

from __future__ import annotations

from .base import EgoStart, RoutePlan, Scenario
from .freeway import SCENARIO as FREEWAY
from .intersection import SCENARIO as INTERSECTION
from .roundabout import SCENARIO as ROUNDABOUT

SCENARIOS: dict[str, Scenario] = {s.name: s for s in (FREEWAY, INTERSECTION, ROUNDABOUT)}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})") from None


__all__ = ["SCENARIOS", "EgoStart", "RoutePlan", "Scenario", "get_scenario"]
