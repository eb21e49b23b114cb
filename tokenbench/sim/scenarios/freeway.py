"""Freeway scenario: a straight N-lane highway with an optional on-ramp and an optional exit.

One parametrised map covers three of LangAuto's highway situations, so a single route can chain them
(merge -> lane changes -> exit), which is how the long track reaches > 500 m:

- the carriageway is highway-env's `RoadNetwork.straight_road_network` (lane 0 is the leftmost; lane
  ids grow to the right, +y in highway-env's frame), split into segments at the ramp and exit;
- the on-ramp copies merge-v0's geometry (`MergeGenericEnv._make_road`): a straight ramp, an 80 m
  SineLane converging onto an 80 m parallel acceleration lane that ends at an `Obstacle`;
- the exit copies exit-v0's geometry (`ExitEnv._create_road`): a 100 m auxiliary lane on the right,
  then a 150 m-radius CircularLane leaving to the right.

Traffic: `vehicles` IDM/MOBIL NPCs (highway-env's `IDMVehicle`) placed around the ego at 20-27 m/s,
some routed to the exit, plus one car on the ramp when there is one. As in highway-fast-v0, only the
ego checks collisions (NPC-NPC contacts are not simulated; NPCs still stop at the ramp's obstacle).

Route planning (`plan_route`): the planned path runs along lane centres, with each instructed lane
change ("change_lane_left/right", the ramp "merge", "take_exit") as a smooth 50 m transition that
starts 10 m after the instruction point. Lane-change instructions need `at_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.lane import CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle

from ..fast_network import FastRoadNetwork
from ..route_path import RUNOUT_M, SAMPLE_M, PathPiece, RoutePath, lane_piece
from ..vehicles import PROXY_NPC_PATH
from .base import EgoStart, ProxyEnvMixin, RoutePlan, Scenario, base_config, place_ego

LANE_W = StraightLane.DEFAULT_WIDTH
RAMP_CONVERGE_M = 80.0  # merge-v0
RAMP_PARALLEL_M = 80.0  # merge-v0
RAMP_AMPLITUDE = 3.25  # merge-v0
EXIT_AUX_M = 100.0  # exit-v0 exit_length
EXIT_RADIUS_M = 150.0  # exit-v0
MAIN_SPEED_LIMIT = 30.0
RAMP_SPEED_LIMIT = 25.0
EXIT_SPEED_LIMIT = 20.0
CHANGE_REACT_M = 10.0  # the transition starts this far after the instruction point
CHANGE_LEN_M = 50.0  # ~2 s at 25 m/s
CHANGE_GRACE_M = 60.0  # both lanes count as route lanes until this far after the transition
END_MARGIN_M = 150.0  # carriageway beyond the route end, so traffic and sensors see road


@dataclass(frozen=True)
class FreewayParams:
    lanes: int = 3
    start_lane: int | str = 1  # lane id (0 = leftmost) or "ramp"
    start_x: float = 20.0  # ego start, metres along x (on the ramp too: the ramp runs along x)
    end_x: float | None = None  # destination "end": the route ends at this x
    ramp_x: float | None = None  # x where the ramp's acceleration lane starts (None: no ramp)
    exit_x: float | None = None  # x where the exit's auxiliary lane starts (None: no exit)
    exit_run_m: float = 60.0  # destination "exit": metres into the exit ramp where the route ends
    vehicles: int = 14
    speed: float | None = None  # ego initial speed; default 25 m/s (20 on the ramp)
    exit_traffic: float = 0.25  # share of NPCs (ahead of the exit) routed to the exit


def _validate(p: FreewayParams, where: str) -> None:
    if not 2 <= p.lanes <= 5:
        raise ValueError(f"{where}: freeway lanes must be 2..5, got {p.lanes}")
    if p.ramp_x is not None and p.ramp_x < RAMP_CONVERGE_M + 60:
        raise ValueError(f"{where}: ramp_x must be >= {RAMP_CONVERGE_M + 60} (room for the ramp)")
    if p.start_lane == "ramp":
        if p.ramp_x is None:
            raise ValueError(f"{where}: start_lane = 'ramp' needs ramp_x")
        if not 0 <= p.start_x < p.ramp_x - RAMP_CONVERGE_M:
            raise ValueError(f"{where}: a ramp start_x must lie on the ramp, "
                             f"in [0, {p.ramp_x - RAMP_CONVERGE_M})")
    elif not (isinstance(p.start_lane, int) and 0 <= p.start_lane < p.lanes):
        raise ValueError(f"{where}: start_lane must be 'ramp' or a lane id in 0..{p.lanes - 1}")
    if p.ramp_x is not None and p.exit_x is not None and p.exit_x < p.ramp_x + RAMP_PARALLEL_M + 50:
        raise ValueError(f"{where}: exit_x must be at least 50 m after the ramp's acceleration lane")


def _extra_lane_spans(p: FreewayParams) -> list[tuple[float, float]]:
    spans = []
    if p.ramp_x is not None:
        spans.append((p.ramp_x, p.ramp_x + RAMP_PARALLEL_M))
    if p.exit_x is not None:
        spans.append((p.exit_x, p.exit_x + EXIT_AUX_M))
    return spans


def carriageway_length(p: FreewayParams) -> float:
    ends = [p.start_x, p.end_x or 0.0]
    if p.ramp_x is not None:
        ends.append(p.ramp_x + RAMP_PARALLEL_M)
    if p.exit_x is not None:
        ends.append(p.exit_x + EXIT_AUX_M)
    return float(max(ends) + END_MARGIN_M)


def breakpoints(p: FreewayParams) -> list[float]:
    xs = {0.0, carriageway_length(p)}
    for a, b in _extra_lane_spans(p):
        xs |= {a, b}
    return sorted(xs)


def node(i: int) -> str:
    return f"hw{i}"


def road_at(p: FreewayParams, x: float) -> tuple[int, float]:
    """(segment index, segment start x) of the carriageway segment containing x."""
    xs = breakpoints(p)
    i = int(np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2))
    return i, xs[i]


def build_network(p: FreewayParams) -> RoadNetwork:
    net = FastRoadNetwork()
    xs = breakpoints(p)
    spans = _extra_lane_spans(p)
    for i, (x0, x1) in enumerate(zip(xs[:-1], xs[1:])):
        extra = any(a <= x0 < b for a, b in spans)
        lanes = p.lanes + (1 if extra else 0)
        RoadNetwork.straight_road_network(lanes, start=x0, length=x1 - x0, nodes_str=(node(i), node(i + 1)),
                                          speed_limit=MAIN_SPEED_LIMIT, net=net)
        if extra:
            net.graph[node(i)][node(i + 1)][p.lanes].speed_limit = RAMP_SPEED_LIMIT
    c = LineType.CONTINUOUS_LINE
    if p.ramp_x is not None:
        y_parallel = p.lanes * LANE_W
        y_approach = y_parallel + 2 * RAMP_AMPLITUDE
        x_converge = p.ramp_x - RAMP_CONVERGE_M
        ramp = StraightLane([0.0, y_approach], [x_converge, y_approach], line_types=[c, c], forbidden=True,
                            speed_limit=RAMP_SPEED_LIMIT)
        y_mid = y_parallel + RAMP_AMPLITUDE
        converge = SineLane([x_converge, y_mid], [p.ramp_x, y_mid], RAMP_AMPLITUDE,
                            2 * np.pi / (2 * RAMP_CONVERGE_M), np.pi / 2, line_types=[c, c],
                            forbidden=True, speed_limit=RAMP_SPEED_LIMIT)
        i_merge, _ = road_at(p, p.ramp_x)
        net.add_lane("ramp0", "ramp1", ramp)
        net.add_lane("ramp1", node(i_merge), converge)
    if p.exit_x is not None:
        x_gore = p.exit_x + EXIT_AUX_M
        i_gore, _ = road_at(p, x_gore)
        centre = np.array([x_gore, p.lanes * LANE_W + EXIT_RADIUS_M])
        net.add_lane(node(i_gore), "exit", CircularLane(centre, EXIT_RADIUS_M, 3 * np.pi / 2, 2 * np.pi,
                                                        line_types=[c, c], forbidden=True,
                                                        speed_limit=EXIT_SPEED_LIMIT))
    return net


def ego_start(p: FreewayParams) -> EgoStart:
    if p.start_lane == "ramp":
        return EgoStart(("ramp0", "ramp1", 0), float(p.start_x), float(p.speed or 20.0))
    i, x0 = road_at(p, p.start_x)
    return EgoStart((node(i), node(i + 1), int(p.start_lane)), float(p.start_x - x0), float(p.speed or 25.0))


class FreewayEnv(ProxyEnvMixin, HighwayEnv):
    """highway-env's HighwayEnv with our parametrised freeway road and traffic placement."""

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"tb_params": FreewayParams(end_x=500.0), "tb_ego": None})
        return cfg

    def _create_road(self) -> None:
        p: FreewayParams = self.config["tb_params"]
        self.road = Road(network=build_network(p), np_random=self.np_random, record_history=False)
        if p.ramp_x is not None:
            self.road.objects.append(Obstacle(self.road, [p.ramp_x + RAMP_PARALLEL_M, p.lanes * LANE_W]))

    def _create_vehicles(self) -> None:
        p: FreewayParams = self.config["tb_params"]
        start: EgoStart = self.config["tb_ego"] or ego_start(p)
        self.controlled_vehicles = []
        ego = place_ego(self, start.lane_index, start.longitudinal, start.speed)
        rng = self.np_random
        npc_class = utils.class_from_path(self.config["other_vehicles_type"])
        length = carriageway_length(p)
        last = node(len(breakpoints(p)) - 1)
        x_ego = float(ego.position[0])
        taken: dict[int, list[float]] = {k: [] for k in range(p.lanes)}
        if start.lane_index[0].startswith("hw"):
            taken[start.lane_index[2]].append(x_ego)
        for _ in range(p.vehicles):
            for _attempt in range(10):
                lane_id = int(rng.integers(p.lanes))
                x = float(rng.uniform(x_ego - 80.0, x_ego + 320.0))
                if not 5.0 <= x <= length - 60.0:
                    continue
                if any(abs(x - other) < 25.0 for other in taken[lane_id]):
                    continue
                i, x0 = road_at(p, x)
                lane = self.road.network.get_lane((node(i), node(i + 1), lane_id))
                speed = float(rng.uniform(20.0, 27.0))
                npc = npc_class(self.road, lane.position(x - x0, 0.0), lane.heading_at(x - x0), speed)
                npc.randomize_behavior()
                to_exit = p.exit_x is not None and x < p.exit_x - 50 and rng.uniform() < p.exit_traffic
                npc.plan_route_to("exit" if to_exit else last)
                npc.check_collisions = False  # highway-fast-v0: only the ego checks collisions
                self.road.vehicles.append(npc)
                taken[lane_id].append(x)
                break
        if p.ramp_x is not None:
            ramp = self.road.network.get_lane(("ramp0", "ramp1", 0))
            ahead = 40.0 if p.start_lane == "ramp" else 30.0
            s = float(np.clip(x_ego + ahead + rng.uniform(-10.0, 10.0), 10.0, ramp.length - 10.0))
            if np.linalg.norm(ramp.position(s, 0.0) - ego.position) > 15.0:
                npc = npc_class(self.road, ramp.position(s, 0.0), ramp.heading_at(s), 20.0, target_speed=25.0)
                npc.randomize_behavior()
                npc.plan_route_to(last)
                npc.check_collisions = False
                self.road.vehicles.append(npc)


def make_env(p: FreewayParams, start: EgoStart) -> FreewayEnv:
    cfg = base_config()
    cfg.update({"tb_params": p, "tb_ego": start, "lanes_count": p.lanes, "vehicles_count": p.vehicles,
                "other_vehicles_type": PROXY_NPC_PATH})
    return FreewayEnv(config=cfg, render_mode="rgb_array")


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


@dataclass(frozen=True)
class _Change:
    x_instr: float  # where the instruction is given (both lanes are route lanes from here)
    x_start: float
    x_end: float
    k_from: int
    k_to: int


def plan_route(net: RoadNetwork, p: FreewayParams, destination: str, events: list, where: str = "route"
               ) -> RoutePlan:
    _validate(p, where)
    if destination not in ("end", "exit"):
        raise ValueError(f"{where}: freeway destination must be 'end' or 'exit', got {destination!r}")
    if destination == "exit" and p.exit_x is None:
        raise ValueError(f"{where}: destination 'exit' needs exit_x")
    if destination == "end" and p.end_x is None:
        raise ValueError(f"{where}: destination 'end' needs end_x")
    n = p.lanes
    kinds = [e.kind for e in events]
    pieces: list[PathPiece] = []
    start = ego_start(p)
    changes: list[_Change] = []
    if p.start_lane == "ramp":
        if "merge" not in kinds:
            raise ValueError(f"{where}: a route starting on the ramp needs a 'merge' instruction")
        ramp = net.get_lane(("ramp0", "ramp1", 0))
        converge = net.get_lane(("ramp1", node(road_at(p, p.ramp_x)[0]), 0))
        pieces.append(lane_piece(ramp, p.start_x, ramp.length))
        pieces.append(lane_piece(converge, 0.0, converge.length))
        s_c0 = (ramp.length - p.start_x) + converge.length
        x_c0, k = float(p.ramp_x), n
        x0 = p.ramp_x + CHANGE_REACT_M
        changes.append(_Change(p.ramp_x, x0, x0 + CHANGE_LEN_M, n, n - 1))
        k = n - 1
    else:
        if "merge" in kinds:
            raise ValueError(f"{where}: 'merge' is only for routes that start on the ramp")
        s_c0, x_c0, k = 0.0, float(p.start_x), int(p.start_lane)
    for e in events:
        if e.kind not in ("change_lane_left", "change_lane_right"):
            continue
        x_at = x_c0 + (e.at_m - s_c0)
        if x_at < x_c0:
            raise ValueError(f"{where}: lane change at {e.at_m} m happens before the carriageway")
        if changes and x_at < changes[-1].x_end:
            raise ValueError(f"{where}: lane change at {e.at_m} m overlaps the previous lane change")
        k_to = k - 1 if e.kind == "change_lane_left" else k + 1
        if not 0 <= k_to < n:
            raise ValueError(f"{where}: {e.kind} at {e.at_m} m leaves the carriageway (lane {k} of {n})")
        changes.append(_Change(x_at, x_at + CHANGE_REACT_M, x_at + CHANGE_REACT_M + CHANGE_LEN_M, k, k_to))
        k = k_to
    if destination == "exit":
        if "take_exit" not in kinds:
            raise ValueError(f"{where}: destination 'exit' needs a 'take_exit' instruction")
        if k != n - 1:
            raise ValueError(f"{where}: to take the exit the route must be in the rightmost lane "
                             f"({n - 1}) by exit_x, but it is in lane {k}")
        if changes and changes[-1].x_end > p.exit_x:
            raise ValueError(f"{where}: the last lane change must end before exit_x")
        x0 = p.exit_x + CHANGE_REACT_M
        changes.append(_Change(p.exit_x, x0, x0 + 40.0, n - 1, n))
        x_end = p.exit_x + EXIT_AUX_M
    else:
        if "take_exit" in kinds:
            raise ValueError(f"{where}: 'take_exit' needs destination 'exit'")
        x_end = float(p.end_x)
    x_stop = x_end if destination == "exit" else x_end + RUNOUT_M  # the carriageway part of the path
    if x_end <= x_c0 + 10:
        raise ValueError(f"{where}: the route ends before it starts (x {x_c0} -> {x_end})")

    xs = np.append(np.arange(x_c0, x_stop, SAMPLE_M), x_stop)
    k0 = changes[0].k_from if changes else k
    k_float = np.full_like(xs, float(k0))
    for c in changes:
        k_float += (c.k_to - c.k_from) * _smoothstep((xs - c.x_start) / (c.x_end - c.x_start))
    spans = _extra_lane_spans(p)
    in_extra = np.zeros_like(xs, dtype=bool)
    for a, b in spans:
        in_extra |= (xs >= a) & (xs <= b)
    n_here = n + in_extra.astype(int)
    k_needed = np.ceil(k_float - 1e-6).astype(int)
    bad = k_needed > n_here - 1
    if bad.any():
        x_bad = float(xs[np.argmax(bad)])
        raise ValueError(f"{where}: the planned lane does not exist at x = {x_bad:.0f} m")
    y = k_float * LANE_W
    ok_lo, ok_hi = -LANE_W / 2 - 1.0 + 0 * y, LANE_W / 2 + 1.0 + 0 * y
    for c in changes:
        zone = (xs >= c.x_instr) & (xs <= c.x_end + CHANGE_GRACE_M)
        lo = min(c.k_from, c.k_to) * LANE_W - LANE_W / 2 - 1.0
        hi = max(c.k_from, c.k_to) * LANE_W + LANE_W / 2 + 1.0
        ok_lo = np.where(zone, np.minimum(ok_lo, lo - y), ok_lo)
        ok_hi = np.where(zone, np.maximum(ok_hi, hi - y), ok_hi)
    speed = np.where(k_float > n - 0.5, RAMP_SPEED_LIMIT, MAIN_SPEED_LIMIT)
    k_round = np.rint(k_float).astype(int)
    pieces.append(PathPiece(xy=np.stack([xs, y], axis=1), road_lo=-LANE_W / 2 - y,
                            road_hi=(n_here - 1) * LANE_W + LANE_W / 2 - y, ok_lo=ok_lo, ok_hi=ok_hi,
                            speed_limit=speed, lanes_left=k_round, lanes_right=n_here - 1 - k_round))
    if destination == "exit":
        exit_lane = net.get_lane((node(road_at(p, p.exit_x + EXIT_AUX_M)[0]), "exit", 0))
        if not 10.0 <= p.exit_run_m <= exit_lane.length - RUNOUT_M:
            raise ValueError(f"{where}: exit_run_m must be in [10, {exit_lane.length - RUNOUT_M:.0f}]")
        pieces.append(lane_piece(exit_lane, 0.0, p.exit_run_m + RUNOUT_M))
        end_point = exit_lane.position(p.exit_run_m, 0.0)
    else:
        end_point = np.array([x_end, float(np.interp(x_end, xs, y))])
    path = RoutePath(pieces, end_point)
    maneuvers = {}
    if p.start_lane == "ramp":
        maneuvers["merge"] = path.project(np.array([p.ramp_x, n * LANE_W]))[0]
    if destination == "exit":
        maneuvers["exit"] = path.project(np.array([p.exit_x, (n - 1) * LANE_W]))[0]
    return RoutePlan(path=path, ego_start=start, maneuvers=maneuvers, place="freeway")


SCENARIO = Scenario(
    name="freeway",
    destinations=("end", "exit"),
    cruise_speed=25.0,
    yield_rule="not_behind",
    params_type=FreewayParams,
    build_network=build_network,
    make_env=make_env,
    plan_route=plan_route,
)
