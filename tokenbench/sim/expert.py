"""Rule-based expert: the upper-bound row of every table and the teacher for data collection.

A planner over privileged state (`Observation.privileged` is the `World`) that outputs the same
waypoints a learned model would (float32 [WAYPOINTS, 2], ego frame, WAYPOINT_DT apart); the shared
PID controller turns them into control. It follows the route's planned path, so it changes lanes,
turns and exits as the route says and ignores misleading instructions by construction.

Per step:
1. Speed target: the route's free-flow speed profile (speed limits, cruise speed, curves;
   `speed_profile.py`).
2. Leaders: vehicles and obstacles ahead whose footprint reaches the ego's corridor (2.3 m from the
   path for an aligned car, more for one standing across it) and that move along the path (or are
   stopped, whatever their heading) -> IDM followers (gap to their rear, their speed along the path).
3. Yielding: other vehicles are predicted at constant speed along their own lanes for 4 s
   (`predict.py`); the ego along its path as if it went on accelerating at IDM's a_max. A conflict
   is a pair of predicted positions closer than 3.5 m within +-1 s of each other. The ego yields,
   by a virtual stop 6 m before its first conflicting position, if the other has the right of way:
   - intersection (`RegulatedRoad`): every NPC the road has not told to yield (`is_yielding`):
     highway-env's RegulatedRoad stops lower-priority NPCs, but never a plain-`Vehicle` ego, and an
     NPC it has not stopped does not stop for anyone;
   - roundabout: entering, circulating traffic; otherwise, as on the freeway (plain `Road`s, nobody
     enforces right of way): first come, first served - anyone who reaches the conflict no later
     than 0.5 s after the ego, unless it follows the ego in its lane (a lane change waits for a gap,
     a car behind a diverging ego is ignored).
   A stop the moving ego cannot make at 5 m/s^2 is dropped (it is committed); at an intersection
   the ego stops at the stop line, never inside the junction (once in, it clears it); a stop is held
   for 5 steps after its conflict was last seen, so the brake does not flicker.
4. Lane-change gating (freeway): when the path leaves the ego's lane within 20 m and a car in the
   target lane is beside the ego (+-8 m) or would close that gap within 3 s, the ego keeps its lane
   (waypoints on its current lane, leaders along it) until the gap opens; a late change is penalised
   by the outside-route-lanes metric like anyone else's.
5. IDM (a_max 1.5, b 2.5 m/s^2, headway 1.2 s, jam gap 4 m, delta 4) integrated over the waypoint
   horizon against all leaders and stops gives the arc lengths of the waypoints on the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from .predict import predict_positions
from .spec import SENSORS, WAYPOINT_DT, WAYPOINTS

if TYPE_CHECKING:  # annotations only
    from .world import World


@dataclass(frozen=True)
class ExpertConfig:
    a_max: float = 1.5
    b_comfort: float = 2.5
    b_max: float = 5.0
    headway_s: float = 1.2
    jam_m: float = 4.0
    delta: float = 4.0
    range_m: float = 70.0
    leader_lateral_m: float = 2.3
    leader_heading_rad: float = np.radians(60.0)
    conflict_horizon_s: float = 4.0
    conflict_dt: float = 0.25
    conflict_tolerance_s: float = 1.0
    conflict_distance_m: float = 3.5
    stop_margin_m: float = 6.0
    hold_steps: int = 5
    change_look_m: float = 20.0  # a lane change is "coming" when the path leaves the lane this far ahead
    change_side_m: float = 8.0  # a target-lane car this close (centre to centre) blocks the change
    change_look_s: float = 3.0  # ... or one that closes that gap within this time
    first_margin_s: float = 0.5
    integration_dt: float = 0.05
    # True: perceive only what the model's sensors show (a vehicle whose centre lies in the BEV's
    # ego-aligned field or the RGB's world-aligned one) instead of everything within range_m; the
    # right-of-way flags of NPCs stay privileged. For the "expert-visible" diagnostic row.
    sensor_view: bool = False


def to_ego_frame(points: np.ndarray, position: np.ndarray, heading: float) -> np.ndarray:
    """World points [n, 2] -> ego frame (x forward, y left) in highway-env's y-down world."""
    d = points - position[None, :]
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([d[:, 0] * c + d[:, 1] * s, d[:, 0] * s - d[:, 1] * c], axis=1)


def in_sensor_view(point: np.ndarray, position: np.ndarray, heading: float) -> bool:
    """Whether a world point lies in the BEV raster's ego-aligned field or the RGB render's
    world-aligned one (tokenbench.sim.spec.SENSORS): what a non-privileged policy can see."""
    s = SENSORS
    x, y = to_ego_frame(np.asarray(point, dtype=np.float64)[None, :], position, heading)[0]
    m = s.bev_metres_per_pixel
    ahead, behind = s.bev_ego_row * m, (s.bev_shape[1] - 1 - s.bev_ego_row) * m
    left, right = s.bev_ego_col * m, (s.bev_shape[2] - 1 - s.bev_ego_col) * m
    in_bev = -behind <= x <= ahead and -right <= y <= left
    half = s.rgb_shape[0] * s.rgb_metres_per_pixel / 2
    d = np.abs(np.asarray(point, dtype=np.float64) - np.asarray(position, dtype=np.float64))
    return bool(in_bev or (d <= half).all())


def _angle(a: float, b: float) -> float:
    return float(abs((a - b + np.pi) % (2 * np.pi) - np.pi))


def idm_acceleration(cfg: ExpertConfig, v: float, v0: float, gaps: list[tuple[float, float]]) -> float:
    """IDM acceleration at speed v toward v0, given (gap, leader speed) constraints (scalar math: hot)."""
    free = 1.0 - (v / max(v0, 0.1)) ** cfg.delta
    acc = cfg.a_max * free
    sqrt_ab = math.sqrt(cfg.a_max * cfg.b_comfort)
    for gap, v_lead in gaps:
        if gap <= 0.1:
            return -cfg.b_max
        s_star = cfg.jam_m + max(0.0, v * cfg.headway_s + v * (v - v_lead) / (2 * sqrt_ab))
        acc = min(acc, cfg.a_max * (free - (s_star / gap) ** 2))
    return min(max(acc, -cfg.b_max), cfg.a_max)


class ExpertPolicy:
    privileged = True
    name = "expert"

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        self.last_waypoints: np.ndarray | None = None
        self._held: dict[int, tuple[float, int]] = {}  # vehicle id -> (stop arc length, steps left)

    def reset(self, route, episode_seed: int = 0) -> None:
        self.last_waypoints = None
        self._held = {}

    # -- perception over privileged state ---------------------------------------------------------
    def _nearby(self, world: World) -> list:
        ego = world.ego
        out = []
        for o in list(world.env.road.vehicles) + list(world.env.road.objects):
            if o is ego:
                continue
            if np.linalg.norm(o.position - ego.position) > self.config.range_m:
                continue
            if self.config.sensor_view and not in_sensor_view(o.position, ego.position, ego.heading):
                continue
            out.append(o)
        return out

    def _leaders(self, world: World, others: list) -> tuple[list[tuple[float, float]], set[int]]:
        cfg, path, ego = self.config, world.path, world.ego
        s0, hint = world.probe.s, world.probe.hint
        gaps, ids = [], set()
        for o in others:
            s, lat, k = path.project(np.asarray(o.position, float), hint=hint, window=(10, 90))
            if s <= s0:
                continue
            diff = _angle(float(o.heading), float(path.heading[k]))
            # half-width of the other's footprint across the path, plus the ego's, plus a margin
            reach = abs(o.LENGTH / 2 * np.sin(diff)) + abs(o.WIDTH / 2 * np.cos(diff)) + ego.WIDTH / 2 + 0.3
            if abs(lat) > max(cfg.leader_lateral_m, reach):
                continue
            moving = float(getattr(o, "speed", 0.0)) > 1.0
            if moving and diff > cfg.leader_heading_rad:
                continue  # crossing traffic: the conflict check handles it
            v_along = max(0.0, float(getattr(o, "speed", 0.0)) * np.cos(diff)) if moving else 0.0
            along = abs(o.LENGTH / 2 * np.cos(diff)) + abs(o.WIDTH / 2 * np.sin(diff))
            gaps.append((s - s0 - ego.LENGTH / 2 - along, v_along))
            ids.add(id(o))
        return gaps, ids

    def _ego_go(self, world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times, arc lengths and positions of the ego if it kept accelerating toward free flow."""
        cfg, path = self.config, world.path
        times = np.arange(cfg.conflict_dt, cfg.conflict_horizon_s + 1e-9, cfg.conflict_dt)
        s, v, t, out = world.probe.s, float(world.ego.speed), 0.0, []
        for target in times:
            while t < target - 1e-9:
                v0 = float(world.free_flow[path.index_at(s)])
                v = max(0.0, v + idm_acceleration(cfg, v, v0, []) * cfg.integration_dt)
                s += v * cfg.integration_dt
                t += cfg.integration_dt
            out.append(s)
        s_go = np.array(out)
        xy, _ = path.pose_at(s_go)
        return times, s_go, xy

    def _has_right_of_way(self, world: World, other, t_ego: float, t_other: float) -> bool:
        """Whether `other` must be let through; t_ego / t_other: when each reaches the conflict."""
        ego = world.ego
        rule = world.scenario.yield_rule
        if rule == "priority":
            # RegulatedRoad decides every 0.5 s which NPCs yield (by lane priority); an NPC it has
            # not stopped will not stop for the ego, whatever the lanes say, so let it through.
            lane = getattr(other, "lane_index", None) or ("", "", 0)
            stopping = getattr(other, "is_yielding", False) and (lane[0].startswith("o") or other.speed < 1.0)
            return not stopping  # a yielding NPC already inside the junction may not stop in time
        if self._follows(world, other):
            return False
        if rule == "ring":
            ring = world.scenario.priority_nodes

            def on_ring(lane_index) -> bool:
                return lane_index is not None and lane_index[0] in ring and lane_index[1] in ring

            other_on_ring = on_ring(getattr(other, "lane_index", None))
            if on_ring(ego.lane_index):
                # circulating: only ring traffic ahead of the ego (whoever is beside or behind must
                # give way; stopping on the ring for them gets the ego hit)
                ahead = float(np.dot(other.position - ego.position, ego.direction)) > 0.0
                return other_on_ring and ahead and t_other <= t_ego + self.config.first_margin_s
            if other_on_ring and ego.lane_index[1] in ring:
                return True  # entering: circulating traffic has the right of way
        # otherwise first come, first served: yield unless the ego clearly gets there first
        return t_other <= t_ego + self.config.first_margin_s

    def _follows(self, world: World, other) -> bool:
        """Whether `other` is behind the ego in the ego's lane, moving the same way."""
        s_o, lat_o, k = world.path.project(np.asarray(other.position, float), hint=world.probe.hint,
                                           window=(40, 40))
        aligned = _angle(float(other.heading), float(world.path.heading[k])) < np.radians(30.0)
        return aligned and s_o < world.probe.s - 1.0 and abs(lat_o - world.probe.lateral) < 2.0

    def _committed(self, s_stop: float, s0: float, v0: float) -> bool:
        """Too late to stop before s_stop at b_max while still moving (a stopped ego just waits)."""
        cfg = self.config
        return v0 > 2.0 and s_stop - s0 < v0 ** 2 / (2 * cfg.b_max) - 0.5

    def _yield_stops(self, world: World, others: list, leader_ids: set[int]) -> list[tuple[float, float]]:
        cfg = self.config
        if not others:
            return []
        times, s_go, ego_xy = self._ego_go(world)
        network = world.env.road.network
        s0, v0 = world.probe.s, float(world.ego.speed)
        # at an intersection the ego waits at the stop line, never inside the junction
        stop_line = None
        if world.scenario.yield_rule == "priority" and "junction" in world.plan.maneuvers:
            stop_line = world.plan.maneuvers["junction"] - world.ego.LENGTH / 2 - 1.0
        stops = []
        close_in_time = np.abs(times[:, None] - times[None, :]) <= cfg.conflict_tolerance_s + 1e-9
        for o in others:
            if id(o) in leader_ids or not isinstance(o, Vehicle):
                continue
            pred = predict_positions(o, network, times)
            dist = np.linalg.norm(ego_xy[:, None, :] - pred[None, :, :], axis=-1)
            hit = (dist < cfg.conflict_distance_m) & close_in_time
            if not hit.any():
                continue
            i_first = int(np.argmax(hit.any(axis=1)))
            j_first = int(np.argmax(hit[i_first]))
            if not self._has_right_of_way(world, o, float(times[i_first]), float(times[j_first])):
                continue
            s_stop = s_go[i_first] - cfg.stop_margin_m
            if stop_line is not None:
                if s0 > stop_line + 1.0:
                    continue  # inside the junction: waiting here would block it, so clear it
                s_stop = min(s_stop, stop_line)
            if self._committed(s_stop, s0, v0):
                continue
            self._held[id(o)] = (max(s_stop, s0), cfg.hold_steps)
        # keep yielding for a few steps after a conflict was last seen (no brake flicker)
        for key, (s_stop, left) in list(self._held.items()):
            if left <= 0 or self._committed(s_stop, s0, v0):
                del self._held[key]
                continue
            self._held[key] = (s_stop, left - 1)
            # a wall whose IDM jam gap leaves the ego centre at s_stop
            stops.append((max(s_stop - s0, 0.0) + cfg.jam_m, 0.0))
        return stops

    # -- planning ---------------------------------------------------------------------------------
    # -- lane-change gating (freeway) --------------------------------------------------------------
    def _target_lane_blocked(self, world: World, target_index: tuple, others: list) -> bool:
        """Whether a vehicle in the target lane is beside the ego or would close in on it."""
        cfg, ego = self.config, world.ego
        lane = world.env.road.network.get_lane(target_index)
        s_e, _ = lane.local_coordinates(np.asarray(ego.position, float))
        v_e = float(ego.speed)
        for o in others:
            if not isinstance(o, Vehicle):
                continue
            s_o, lat_o = lane.local_coordinates(np.asarray(o.position, float))
            if abs(lat_o) > 2.5:
                continue
            gap = s_o - s_e
            v_o = float(o.speed)
            if -cfg.change_side_m < gap < cfg.change_side_m:
                return True
            if gap <= -cfg.change_side_m and (v_o - v_e) * cfg.change_look_s > -gap - cfg.change_side_m:
                return True
            if gap >= cfg.change_side_m and (v_e - v_o) * cfg.change_look_s > gap - cfg.change_side_m:
                return True
        return False

    def _hold_lane(self, world: World, others: list):
        """The ego's lane if the route is about to leave it and the target lane is not free, else None."""
        if world.scenario.name != "freeway":
            return None
        ego, path = world.ego, world.path
        lane = ego.lane
        ahead_xy, ahead_h = path.pose_at(world.probe.s + self.config.change_look_m)
        _, lat_ahead = lane.local_coordinates(ahead_xy)
        if abs(lat_ahead) < 1.0:
            return None  # the route stays in this lane
        target = world.env.road.network.get_closest_lane_index(ahead_xy, float(ahead_h))
        if target[:2] == ego.lane_index[:2] and abs(target[2] - ego.lane_index[2]) != 1:
            return None
        return lane if self._target_lane_blocked(world, target, others) else None

    def _lane_leaders(self, world: World, lane, others: list) -> list[tuple[float, float]]:
        """IDM constraints along a held lane (same footprint rule as along the path)."""
        ego = world.ego
        s_e, _ = lane.local_coordinates(np.asarray(ego.position, float))
        gaps = []
        for o in others:
            s_o, lat_o = lane.local_coordinates(np.asarray(o.position, float))
            if s_o <= s_e or s_o - s_e > self.config.range_m:
                continue
            diff = _angle(float(o.heading), float(lane.heading_at(s_o)))
            reach = abs(o.LENGTH / 2 * np.sin(diff)) + abs(o.WIDTH / 2 * np.cos(diff)) + ego.WIDTH / 2 + 0.3
            if abs(lat_o) > max(self.config.leader_lateral_m, reach):
                continue
            v_along = max(0.0, float(getattr(o, "speed", 0.0)) * np.cos(diff))
            gaps.append((s_o - s_e - ego.LENGTH / 2 - o.LENGTH / 2, v_along))
        return gaps

    # -- planning ---------------------------------------------------------------------------------
    def plan(self, world: World) -> np.ndarray:
        cfg, path, ego = self.config, world.path, world.ego
        others = self._nearby(world)
        held = self._hold_lane(world, others)
        if held is None:
            gaps, leader_ids = self._leaders(world, others)
            stops = self._yield_stops(world, others, leader_ids)
        else:
            gaps, stops = self._lane_leaders(world, held, others), []
        constraints = gaps + stops
        self.last_constraints = {"leaders": gaps, "stops": stops, "holding": held is not None}
        s, v, t = world.probe.s, float(ego.speed), 0.0
        s_start = s
        out = []
        for k in range(1, WAYPOINTS + 1):
            while t < k * WAYPOINT_DT - 1e-9:
                v0 = float(world.free_flow[path.index_at(s)])
                moved = s - s_start
                gaps_now = [(g + vl * t - moved, vl) for g, vl in constraints]
                v = max(0.0, v + idm_acceleration(cfg, v, v0, gaps_now) * cfg.integration_dt)
                s += v * cfg.integration_dt
                t += cfg.integration_dt
            out.append(s)
        if held is None:
            xy, _ = path.pose_at(np.array(out))
        else:
            s_lane, _ = held.local_coordinates(np.asarray(ego.position, float))
            xy = np.array([held.position(s_lane + (sk - s_start), 0.0) for sk in out])
        wp = to_ego_frame(xy, np.asarray(ego.position, float), float(ego.heading)).astype(np.float32)
        self.last_waypoints = wp
        return wp

    def act(self, obs) -> np.ndarray:
        if obs.privileged is None:
            raise ValueError("the expert needs privileged state (Observation.privileged is None)")
        return self.plan(obs.privileged)
