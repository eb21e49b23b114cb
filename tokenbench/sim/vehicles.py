"""Vehicle classes of the driving proxy.

`EgoVehicle` is highway-env's kinematic bicycle `Vehicle` (what ContinuousAction drives) with three
changes: it cannot reverse (MIN_SPEED 0 and the speed clamped at 0: braking at standstill would
otherwise drive it backwards),
it is drawn green (a continuous-action ego is drawn yellow, like NPCs), and its constant-speed
prediction (used by `RegulatedRoad` to decide who yields) integrates the same bicycle model
without `copy.deepcopy(self)`, which on a plain `Vehicle` copies the whole road every time.

NPCs are `ProxyIDMVehicle`s (highway-env's IDMVehicle that cannot reverse) or subclasses:
`IntersectionIDMVehicle` is empty: `IntersectionEnv._make_vehicles` writes DISTANCE_WANTED /
COMFORT_ACC_* onto the NPC class, and this keeps those writes off `IDMVehicle` (simulator-notes §5,
cross-env contamination); `RoundaboutIDMVehicle` adds a give-way rule at the ring entry.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

EGO_COLOR = (50, 200, 0)  # highway-env's own EGO_COLOR (green)


class EgoVehicle(Vehicle):
    MIN_SPEED = 0.0
    MAX_SPEED = 40.0

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0) -> None:
        super().__init__(road, position, heading, speed)
        self.color = EGO_COLOR

    def step(self, dt: float) -> None:
        super().step(dt)
        # Vehicle.clip_actions only pulls the speed back towards MIN_SPEED at 1 m/s^2 per m/s, so a
        # braking car still creeps backwards; a brake never reverses a real car
        if self.speed < 0.0:
            self.speed = 0.0

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Same kinematics as `Vehicle.step` with zero acceleration and the current steering."""
        steering = self.action["steering"] if self.prediction_type == "constant_steering" else 0.0
        beta = np.arctan(0.5 * np.tan(steering))
        position, heading, speed = np.array(self.position, dtype=float), float(self.heading), self.speed
        positions, headings, last = [], [], 0.0
        for t in times:
            dt = float(t) - last
            last = float(t)
            position = position + speed * np.array([np.cos(heading + beta), np.sin(heading + beta)]) * dt
            heading += speed * np.sin(beta) / (self.LENGTH / 2) * dt
            positions.append(position.copy())
            headings.append(heading)
        return positions, headings


class ProxyIDMVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL NPC that cannot reverse.

    `ControlledVehicle` keeps MIN_SPEED = -40 m/s, and IDM with target speed 0 (what RegulatedRoad
    sets on a yielding NPC) brakes through zero: yielding NPCs at intersection-v0 back up into the
    junction. MIN_SPEED 0 makes `Vehicle.clip_actions` stop them instead.
    """

    MIN_SPEED = 0.0

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:  # as EgoVehicle.step
            self.speed = 0.0


PROXY_NPC_PATH = f"{ProxyIDMVehicle.__module__}.ProxyIDMVehicle"


class IntersectionIDMVehicle(ProxyIDMVehicle):
    """IDM traffic for intersections; absorbs the env's class-attribute writes."""


INTERSECTION_NPC_PATH = f"{IntersectionIDMVehicle.__module__}.IntersectionIDMVehicle"


class RoundaboutIDMVehicle(ProxyIDMVehicle):
    """IDM traffic that gives way to circulating traffic before entering a roundabout's ring.

    highway-env's roundabout NPCs enter the ring without looking (roundabout-v0 has one entering
    car); with the proxy's steady inflow they would ram the ring traffic. On an entry lane (one whose
    end node is a ring node), the car brakes to stop at the lane end while any vehicle on the ring is
    within `GIVE_WAY_M` of the merge point and moving towards it. `ring_nodes` is set by the scenario.
    """

    ring_nodes: frozenset[str] = frozenset()
    GIVE_WAY_M = 40.0
    STOP_BEFORE_END_M = 4.5  # the front stays ~2 m before the entry's end
    LOOK_M = 45.0  # start checking this far before the lane end

    def _entry_ahead(self) -> tuple[float, np.ndarray] | None:
        """(distance to the ring, merge point) if the next ring entry is within LOOK_M, else None."""
        _from, _to, _ = self.lane_index
        if _from in self.ring_nodes:
            return None
        s, _ = self.lane.local_coordinates(self.position)
        to_end = self.lane.length - s
        if _to in self.ring_nodes:
            return to_end, self.lane.position(self.lane.length, 0.0)
        for idx in self.route or []:
            if idx[0] == _to and idx[1] in self.ring_nodes:  # the entry SineLane after this arm
                entry = self.road.network.get_lane((idx[0], idx[1], 0))
                return to_end + entry.length, entry.position(entry.length, 0.0)
        return None

    def act(self, action=None) -> None:
        super().act(action)
        if self.crashed or not self.ring_nodes or self.lane_index is None:
            return
        ahead = self._entry_ahead()
        if ahead is None or ahead[0] > self.LOOK_M:
            return
        to_end, merge = ahead
        for other in self.road.vehicles:
            if other is self or other.lane_index is None:
                continue
            o_from, o_to, _ = other.lane_index
            if o_from not in self.ring_nodes or o_to not in self.ring_nodes:
                continue
            rel = merge - other.position
            if np.linalg.norm(rel) < self.GIVE_WAY_M and float(np.dot(rel, other.velocity)) > 0:
                stop = max(to_end - self.STOP_BEFORE_END_M, 0.5)
                self.action["acceleration"] = min(self.action["acceleration"],
                                                  -min(self.speed ** 2 / (2 * stop), 6.0))
                return


ROUNDABOUT_NPC_PATH = f"{RoundaboutIDMVehicle.__module__}.RoundaboutIDMVehicle"
