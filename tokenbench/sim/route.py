"""A route: what a track file defines (scenario, destination, instruction sequence, seed, params)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class InstructionEvent:
    """A navigation instruction the navigator gives once the ego has driven `at_m` metres of the route.

    In a route file an event gives either `at_m` or `before_m` (metres before the maneuver point of
    its kind: the junction for turns and roundabout exits, the exit for "take_exit", the merge for
    "merge"); the loader resolves `before_m` to `at_m`.
    """

    kind: str
    at_m: float = 0.0


@dataclass(frozen=True)
class Route:
    id: str
    track: str
    scenario: str  # "freeway" | "intersection" | "roundabout"
    destination: str
    instructions: tuple[InstructionEvent, ...]
    seed: int  # base traffic seed; episodes use traffic_seed(seed, seed_offset)
    length_m: float  # measured along the planned lane chain
    params: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "track": self.track, "scenario": self.scenario,
                "destination": self.destination,
                "instructions": [{"kind": e.kind, "at_m": e.at_m} for e in self.instructions],
                "seed": self.seed, "length_m": self.length_m, "params": dict(self.params),
                "description": self.description}


SEED_STRIDE = 100_003  # a prime, larger than any route seed: offsets never map one route onto another


def traffic_seed(route_seed: int, seed_offset: int = 0) -> int:
    """The env seed of an episode: `seed_offset` shifts every route's traffic at once (held-out runs)."""
    if seed_offset < 0:
        raise ValueError(f"seed offset must be >= 0, got {seed_offset}")
    return int(route_seed) + SEED_STRIDE * int(seed_offset)
