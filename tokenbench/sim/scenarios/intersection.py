"""Intersection scenario: highway-env's intersection-v0 4-way junction, turning left / straight / right.

The map is intersection-v0's own (`IntersectionEnv._make_road`: one lane each way, 100 m arms,
`RegulatedRoad` with lane priorities: the east-west road has priority over the ego's south-north
road). Routes start on the south arm ("o0") and leave through o1 (left), o2 (straight) or o3
(right). Where a route needs more approach or exit road than the 100 m arms, every arm is extended
by straight road of the same lane geometry (`extend_arm`), so the junction and its traffic are
unchanged.

Traffic is intersection-v0's: `initial_vehicles` NPCs pre-simulated for 3 s, then one spawn attempt
per policy step at a random arm with `spawn_probability` (0.06 per 0.1 s step = the env's 0.6 per
1 s step at its default 1 Hz policy rate, simulator-notes §6.4). NPCs are `IntersectionIDMVehicle`
so the env's class-attribute writes stay off `IDMVehicle`. NPCs yield to the ego when the
RegulatedRoad gives the ego priority; the ego must yield otherwise (the expert does).
"""

from __future__ import annotations

from dataclasses import dataclass

from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.regulation import RegulatedRoad

from ..route_path import RUNOUT_M, RoutePath
from ..vehicles import INTERSECTION_NPC_PATH
from .base import EgoStart, ProxyEnvMixin, RoutePlan, Scenario, base_config, place_ego
from .lane_chain import chain_lanes, chain_pieces, extend_arm, lane_start_s, locate, reuse_env_road

ARM_M = 100.0  # intersection-v0 access_length
EXITS = {"left": 1, "straight": 2, "right": 3}
TURN_KINDS = {"left": "turn_left", "straight": "go_straight", "right": "turn_right"}


@dataclass(frozen=True)
class IntersectionParams:
    approach_m: float = 40.0  # ego start: metres before the junction entry (end of the south arm)
    exit_run_m: float = 30.0  # route end: metres into the exit arm
    spawn_probability: float = 0.06  # NPC spawn attempt per policy step
    initial_vehicles: int = 10
    speed: float = 9.0  # ego initial speed, m/s (lane speed limit 10)
    arm_speed_limit: float = 10.0  # speed limit on the straight road added beyond the 100 m arms


def extension_m(p: IntersectionParams) -> float:
    """Straight road added to every arm (0 when the 100 m arms suffice, run-out included)."""
    need = max(p.approach_m + 10.0 - ARM_M, p.exit_run_m + RUNOUT_M + 10.0 - ARM_M, 0.0)
    return float(need)


def build_network(p: IntersectionParams):
    net = reuse_env_road(IntersectionEnv)
    ext = extension_m(p)
    for k in range(4):
        limit = p.arm_speed_limit
        extend_arm(net, (f"o{k}", f"ir{k}", 0), ext, before=True, node=f"in{k}", speed_limit=limit)
        extend_arm(net, (f"il{k}", f"o{k}", 0), ext, before=False, node=f"out{k}", speed_limit=limit)
    return net


def _nodes(p: IntersectionParams, destination: str) -> list[str]:
    k = EXITS[destination]
    nodes = ["o0", "ir0", f"il{k}", f"o{k}"]
    if extension_m(p) > 0:
        nodes = ["in0", *nodes, f"out{k}"]
    return nodes


def ego_start(net, p: IntersectionParams) -> EgoStart:
    entry = net.get_lane(("o0", "ir0", 0))
    back = p.approach_m - entry.length
    if back <= 0:
        return EgoStart(("o0", "ir0", 0), float(entry.length - p.approach_m), float(p.speed))
    ext = net.get_lane(("in0", "o0", 0))
    return EgoStart(("in0", "o0", 0), float(ext.length - back), float(p.speed))


class IntersectionProxyEnv(ProxyEnvMixin, IntersectionEnv):
    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"tb_params": IntersectionParams(), "tb_ego": None})
        return cfg

    def _make_road(self) -> None:
        p: IntersectionParams = self.config["tb_params"]
        self.road = RegulatedRoad(network=build_network(p), np_random=self.np_random, record_history=False)

    def _make_vehicles(self, n_vehicles: int = 10) -> None:
        p: IntersectionParams = self.config["tb_params"]
        super()._make_vehicles(p.initial_vehicles)
        start: EgoStart = self.config["tb_ego"] or ego_start(self.road.network, p)
        place_ego(self, start.lane_index, start.longitudinal, start.speed)


def make_env(p: IntersectionParams, start: EgoStart) -> IntersectionProxyEnv:
    cfg = base_config()
    cfg.update({"tb_params": p, "tb_ego": start, "other_vehicles_type": INTERSECTION_NPC_PATH,
                "spawn_probability": p.spawn_probability, "initial_vehicle_count": p.initial_vehicles,
                "controlled_vehicles": 1, "destination": "o1"})
    return IntersectionProxyEnv(config=cfg, render_mode="rgb_array")


def plan_route(net, p: IntersectionParams, destination: str, events: list, where: str = "route") -> RoutePlan:
    if destination not in EXITS:
        raise ValueError(f"{where}: intersection destination must be one of {sorted(EXITS)}, "
                         f"got {destination!r}")
    kinds = [e.kind for e in events]
    wanted = TURN_KINDS[destination]
    if wanted not in kinds:
        raise ValueError(f"{where}: destination {destination!r} needs a {wanted!r} instruction")
    others = {TURN_KINDS[d] for d in EXITS if d != destination} & set(kinds)
    if others:
        raise ValueError(f"{where}: instructions {sorted(others)} contradict destination {destination!r}")
    if not 5.0 <= p.approach_m <= 400.0 or not 5.0 <= p.exit_run_m <= 400.0:
        raise ValueError(f"{where}: approach_m and exit_run_m must be in [5, 400]")
    start = ego_start(net, p)
    chain = chain_lanes(net, _nodes(p, destination))
    chain = chain[[c[:2] for c in chain].index(start.lane_index[:2]):]
    k = EXITS[destination]
    n_arm = [c[0] for c in chain].index(f"il{k}")
    head, tail = chain[:n_arm], chain[n_arm:]  # tail: the exit arm and its extension
    k_end, s_end = locate(net, tail, p.exit_run_m)
    k_run, s_run = locate(net, tail, p.exit_run_m + RUNOUT_M)
    end_point = net.get_lane(tail[k_end]).position(s_end, 0.0)
    path = RoutePath(chain_pieces(net, head + tail[:k_run + 1], start.longitudinal, s_run), end_point)
    maneuvers = {"junction": lane_start_s(path, net, ("ir0", f"il{k}", 0)),
                 "junction_exit": lane_start_s(path, net, (f"il{k}", f"o{k}", 0))}
    return RoutePlan(path=path, ego_start=start, maneuvers=maneuvers, place="intersection")


SCENARIO = Scenario(
    name="intersection",
    destinations=tuple(EXITS),
    cruise_speed=20.0,  # only reachable on extended arms: the junction's lanes are limited to 10 m/s
    yield_rule="priority",
    params_type=IntersectionParams,
    build_network=build_network,
    make_env=make_env,
    plan_route=plan_route,
    maneuver_kinds=TURN_KINDS,
)
