"""Per-step facts the metric monitor needs, computed from the simulator state (simulator-notes §4).

highway-env only reports collisions (`vehicle.crashed`, without the partner); everything else is
derived here:

- off-road: the ego centre is on no lane, with a 1 m margin (`AbstractLane.on_lane(margin=1)`):
  `vehicle.on_road` only tests the heading-weighted closest lane, and the lane graph has small gaps;
- wrong way: the ego is on some lane whose heading differs by more than 135 deg, on no lane within
  45 deg, and moves faster than 0.5 m/s (inside junctions lanes overlap, hence the second clause);
- collision partner: the nearest other object at the first crashed step; an `Obstacle` or other
  static `RoadObject` makes it a static collision, anything else a vehicle collision;
- route progress and lateral offset: the projection onto the route path (`RoutePath.project`).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from ..metrics.monitor import StepFacts

OFF_ROAD_MARGIN_M = 1.0
WRONG_WAY_RAD = np.radians(135.0)
RIGHT_WAY_RAD = np.radians(45.0)
WRONG_WAY_MIN_SPEED = 0.5


def _angle(a: float, b: float) -> float:
    return float(abs((a - b + np.pi) % (2 * np.pi) - np.pi))


def lane_status(network, position: np.ndarray, heading: float) -> tuple[bool, bool]:
    """(on some lane, on a lane against its direction and on none along it)."""
    on_any, against, along = False, False, False
    for to_dict in network.graph.values():
        for lanes in to_dict.values():
            for lane in lanes:
                s, lat = lane.local_coordinates(position)
                if not lane.on_lane(position, s, lat, margin=OFF_ROAD_MARGIN_M):
                    continue
                on_any = True
                diff = _angle(heading, lane.heading_at(s))
                if diff > WRONG_WAY_RAD:
                    against = True
                elif diff < RIGHT_WAY_RAD:
                    along = True
    return on_any, against and not along


def collision_kind(env) -> str:
    """'vehicle' or 'static': the class of the object nearest to the (crashed) ego."""
    ego = env.vehicle
    others = [v for v in env.road.vehicles if v is not ego] + list(env.road.objects)
    if not others:
        return "vehicle"
    nearest = min(others, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
    return "vehicle" if isinstance(nearest, Vehicle) else "static"


class Probe:
    """Turns the env state after each policy step into `StepFacts` for one route."""

    def __init__(self, env, path):
        self.env = env.unwrapped
        self.path = path
        ego = self.env.vehicle
        self.s, self.lateral, self.hint = path.project(np.asarray(ego.position, float))
        self.last_position = np.array(ego.position, dtype=float)
        self.crash_seen = False

    def facts(self, t: float) -> StepFacts:
        env, path = self.env, self.path
        ego = env.vehicle
        position = np.asarray(ego.position, dtype=float)
        self.s, self.lateral, self.hint = path.project(position, hint=self.hint)
        i = path.index_at(self.s)
        on_road, wrong = lane_status(env.road.network, position, float(ego.heading))
        wrong = wrong and ego.speed > WRONG_WAY_MIN_SPEED
        deviation = max(0.0, self.lateral - path.road_hi[i], path.road_lo[i] - self.lateral)
        in_lanes = bool(path.ok_lo[i] <= self.lateral <= path.ok_hi[i])
        kind = None
        if ego.crashed and not self.crash_seen:
            kind = collision_kind(env)
            self.crash_seen = True
        driven = float(np.linalg.norm(position - self.last_position))
        self.last_position = position.copy()
        return StepFacts(t=t, s=self.s, lateral=self.lateral, speed=float(ego.speed), driven_m=driven,
                         on_road=on_road, wrong_way=wrong, in_route_lanes=in_lanes, deviation_m=deviation,
                         collision=kind)
