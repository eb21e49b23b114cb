"""Notice events (LangAuto-Notice): hazards the navigator warns about, detected on the sim state.

- "notice_braking_ahead": the nearest vehicle ahead on the route, within 40 m, decelerates harder
  than 2.5 m/s^2 while still moving;
- "notice_merging_right": on a freeway with an on-ramp, while the ego is on the carriageway, a
  vehicle on the ramp or its acceleration lane is within 60 m ahead / 20 m behind the ego.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the world imports nothing from here; annotations only
    from .world import World

BRAKING_DECEL = -2.5
BRAKING_RANGE_M = 40.0
LEADER_LATERAL_M = 2.3
RAMP_LANE_M = 80.0  # the acceleration lane (freeway.RAMP_PARALLEL_M)


def braking_ahead(world: World) -> bool:
    ego, path = world.ego, world.path
    s0, hint = world.probe.s, world.probe.hint
    best = None
    for v in world.env.road.vehicles:
        if v is ego or np.linalg.norm(v.position - ego.position) > BRAKING_RANGE_M + 10:
            continue
        s, lat, _ = path.project(np.asarray(v.position, float), hint=hint, window=(5, 60))
        if s <= s0 or abs(lat) > LEADER_LATERAL_M or s - s0 > BRAKING_RANGE_M:
            continue
        if best is None or s < best[0]:
            best = (s, v)
    if best is None:
        return False
    v = best[1]
    return float(v.action.get("acceleration", 0.0)) < BRAKING_DECEL and v.speed > 1.0


def merging_right(world: World) -> bool:
    params = world.params
    if world.scenario.name != "freeway" or getattr(params, "ramp_x", None) is None:
        return False
    ego = world.ego
    if ego.lane_index[0].startswith("ramp"):
        return False
    n = params.lanes
    for v in world.env.road.vehicles:
        if v is ego:
            continue
        x = float(v.position[0])
        on_ramp = v.lane_index[0].startswith("ramp") or (
            v.lane_index[2] == n and params.ramp_x <= x <= params.ramp_x + RAMP_LANE_M)
        if on_ramp and -20.0 <= x - float(ego.position[0]) <= 60.0:
            return True
    return False


def detect_notice(world: World) -> str | None:
    if merging_right(world):
        return "notice_merging_right"
    if braking_ahead(world):
        return "notice_braking_ahead"
    return None
