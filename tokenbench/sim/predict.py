"""Constant-speed prediction of other vehicles along their own lane routes (for the expert).

highway-env's `ControlledVehicle.predict_trajectory_constant_speed` goes through
`RoadNetwork.position_heading_along_route`, which checks a `None` lane id against the *current* road
and raises IndexError, e.g. for a ring-lane-1 NPC whose route continues into a one-lane exit
(simulator-notes §6.6). This re-implementation walks the lanes itself: it starts on the vehicle's
target lane when that is on its current road (a lane change in progress), resolves a `None` lane id
to the current id clamped to the number of lanes of *that* road, and past the end of the known route
continues straight. Vehicles without a route (the ego, obstacles) move straight at constant speed.
"""

from __future__ import annotations

import numpy as np


def _next_lanes(vehicle, network, first: tuple) -> list[tuple]:
    route = list(getattr(vehicle, "route", None) or [])
    # drop the route entries up to and including the current road
    for k, idx in enumerate(route):
        if idx[:2] == first[:2]:
            route = route[k + 1:]
            break
    lanes, prev = [first], first
    for idx in route[:4]:
        if idx[0] != prev[1]:
            break
        n = len(network.graph[idx[0]][idx[1]])
        lane_id = idx[2] if idx[2] is not None else min(prev[2], n - 1)
        lane_id = int(np.clip(lane_id, 0, n - 1))
        prev = (idx[0], idx[1], lane_id)
        lanes.append(prev)
    return lanes


def predict_positions(vehicle, network, times: np.ndarray) -> np.ndarray:
    """World positions [len(times), 2] at constant speed along the vehicle's lanes."""
    position = np.asarray(vehicle.position, dtype=float)
    speed = max(float(vehicle.speed), 0.0)
    distances = speed * np.asarray(times, dtype=float)
    if not hasattr(vehicle, "route") or getattr(vehicle, "lane_index", None) is None:
        direction = np.array([np.cos(vehicle.heading), np.sin(vehicle.heading)])
        return position[None, :] + distances[:, None] * direction[None, :]
    first = vehicle.lane_index
    target = getattr(vehicle, "target_lane_index", None)
    if target is not None and target[:2] == first[:2]:
        first = target
    lanes = _next_lanes(vehicle, network, first)
    lane = network.get_lane(lanes[0])
    s0, _ = lane.local_coordinates(position)
    out = np.empty((distances.shape[0], 2))
    for i, d in enumerate(distances):
        s, k = s0 + d, 0
        lane = network.get_lane(lanes[0])
        while s > lane.length and k + 1 < len(lanes):
            s -= lane.length
            k += 1
            lane = network.get_lane(lanes[k])
        if s > lane.length:
            end = lane.position(lane.length, 0.0)
            h = lane.heading_at(lane.length)
            out[i] = end + (s - lane.length) * np.array([np.cos(h), np.sin(h)])
        else:
            out[i] = lane.position(s, 0.0)
    return out
