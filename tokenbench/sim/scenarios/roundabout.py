"""Roundabout scenario: highway-env's roundabout-v0, entering from the south, leaving at exit 1, 2 or 3.

The map is roundabout-v0's own (`RoundaboutEnv._make_road`: a two-lane ring of radius 20/24 m, four
SineLane entries and exits, 127.5 m straight arms). Routes enter from the south ("ser") on the
outer ring lane and leave by the first (east, "exr"), second (north, "nxr") or third (west, "wxr")
exit, counter-clockwise as in the env. Arms are extended with straight road when a route needs a
longer approach or exit run (`extend_arm`); the ring is unchanged. The ring lanes do not touch the
entry/exit SineLanes (gaps of ~4.5 m): the route path bridges them with straight connectors
(simulator-notes §6.6) and the off-road test allows a 1 m margin.

Traffic: roundabout-v0's initial NPCs (on the ring just before the south entry and one entering from
the east), plus a steady inflow the original env lacks (a route with a long approach would otherwise
meet an empty ring): each policy step, each of the other three entries spawns an IDM NPC with
`spawn_probability`, routed to a random other exit; NPCs are removed near the end of their exit arm.
NPCs are `RoundaboutIDMVehicle`s: highway-env's IDM plus a give-way rule at the ring entry (the
original NPCs enter without looking, which with an inflow makes them ram circulating cars). The
expert, too, gives way to circulating traffic when it enters, and on the ring yields only to ring
traffic (`yield_rule = "ring"`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.road import Road

from ..route_path import RUNOUT_M, RoutePath
from ..vehicles import ROUNDABOUT_NPC_PATH, RoundaboutIDMVehicle
from .base import EgoStart, ProxyEnvMixin, RoutePlan, Scenario, base_config, place_ego
from .lane_chain import chain_lanes, chain_pieces, extend_arm, lane_start_s, locate, reuse_env_road

EXIT_NODES = {"exit_1": ["ex", "exs", "exr"], "exit_2": ["ex", "ee", "nx", "nxs", "nxr"],
              "exit_3": ["ex", "ee", "nx", "ne", "wx", "wxs", "wxr"]}
EXIT_KINDS = {"exit_1": "roundabout_exit_1", "exit_2": "roundabout_exit_2", "exit_3": "roundabout_exit_3"}
ENTRY_ARMS = {"s": ("ser", "ses"), "e": ("eer", "ees"), "n": ("ner", "nes"), "w": ("wer", "wes")}
EXIT_ARMS = {"s": ("sxs", "sxr"), "e": ("exs", "exr"), "n": ("nxs", "nxr"), "w": ("wxs", "wxr")}
OUTER = 1  # ring lane id of the outer lane (radius 24 m), the one the south entry joins
RING_NODES = frozenset({"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"})
RoundaboutIDMVehicle.ring_nodes = RING_NODES


@dataclass(frozen=True)
class RoundaboutParams:
    approach_m: float = 30.0  # ego start: metres before the ring (end of the entry SineLane)
    exit_run_m: float = 30.0  # route end: metres along the exit arm after the exit SineLane
    spawn_probability: float = 0.015  # per policy step and per other entry
    speed: float = 8.0  # ego initial speed, m/s
    arm_speed_limit: float = 20.0  # speed limit on the straight road added beyond the arms


def _arm_length(net) -> float:
    return float(net.get_lane(("ser", "ses", 0)).length)


def _entry_sine_length(net) -> float:
    return float(net.get_lane(("ses", "se", 0)).length)


def extension_m(p: RoundaboutParams) -> float:
    arm = 127.5  # roundabout-v0: access 170 m - dev/2 42.5 m
    entry_sine = 17.0
    return float(max(p.approach_m - entry_sine + 10.0 - arm, p.exit_run_m + RUNOUT_M + 10.0 - arm, 0.0))


def build_network(p: RoundaboutParams):
    net = reuse_env_road(RoundaboutEnv)
    ext = extension_m(p)
    for arm, (a, b) in ENTRY_ARMS.items():
        extend_arm(net, (a, b, 0), ext, before=True, node=f"in_{arm}", speed_limit=p.arm_speed_limit)
    for arm, (a, b) in EXIT_ARMS.items():
        extend_arm(net, (a, b, 0), ext, before=False, node=f"out_{arm}", speed_limit=p.arm_speed_limit)
    return net


def ego_start(net, p: RoundaboutParams) -> EgoStart:
    on_arm = p.approach_m - _entry_sine_length(net)
    if on_arm <= 0:
        raise ValueError(f"approach_m must exceed the entry SineLane ({_entry_sine_length(net):.1f} m)")
    arm = _arm_length(net)
    if on_arm <= arm:
        return EgoStart(("ser", "ses", 0), float(arm - on_arm), float(p.speed))
    ext = net.get_lane(("in_s", "ser", 0))
    return EgoStart(("in_s", "ser", 0), float(ext.length - (on_arm - arm)), float(p.speed))


class RoundaboutProxyEnv(ProxyEnvMixin, RoundaboutEnv):
    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"tb_params": RoundaboutParams(), "tb_ego": None})
        return cfg

    def _make_road(self) -> None:
        p: RoundaboutParams = self.config["tb_params"]
        self.road = Road(network=build_network(p), np_random=self.np_random, record_history=False)

    def _make_vehicles(self) -> None:
        p: RoundaboutParams = self.config["tb_params"]
        super()._make_vehicles()
        start: EgoStart = self.config["tb_ego"] or ego_start(self.road.network, p)
        place_ego(self, start.lane_index, start.longitudinal, start.speed)

    def step(self, action):
        result = super().step(action)
        self._clear_vehicles()
        self._spawn_vehicles()
        return result

    def _spawn_vehicles(self) -> None:
        p: RoundaboutParams = self.config["tb_params"]
        npc_class = utils.class_from_path(self.config["other_vehicles_type"])
        for arm in ("e", "n", "w"):
            if self.np_random.uniform() >= p.spawn_probability:
                continue
            a, b = ENTRY_ARMS[arm]
            lane = self.road.network.get_lane((a, b, 0))
            s = 5.0 + self.np_random.normal()
            position = lane.position(s, 0.0)
            if any(np.linalg.norm(v.position - position) < 15.0 for v in self.road.vehicles):
                continue
            npc = npc_class(self.road, position, lane.heading_at(s), 14.0 + 2.0 * self.np_random.normal())
            exits = [EXIT_ARMS[x][1] for x in EXIT_ARMS if x != arm]
            npc.plan_route_to(exits[int(self.np_random.integers(len(exits)))])
            npc.randomize_behavior()
            self.road.vehicles.append(npc)

    def _clear_vehicles(self) -> None:
        ends = {b for _, b in EXIT_ARMS.values()}

        def leaving(v) -> bool:
            return v.lane_index[1] in ends and v.lane.local_coordinates(v.position)[0] >= v.lane.length - 15.0

        keep = self.controlled_vehicles
        self.road.vehicles = [v for v in self.road.vehicles if v in keep or not leaving(v)]


def make_env(p: RoundaboutParams, start: EgoStart) -> RoundaboutProxyEnv:
    cfg = base_config()
    cfg.update({"tb_params": p, "tb_ego": start, "other_vehicles_type": ROUNDABOUT_NPC_PATH})
    return RoundaboutProxyEnv(config=cfg, render_mode="rgb_array")


def plan_route(net, p: RoundaboutParams, destination: str, events: list, where: str = "route") -> RoutePlan:
    if destination not in EXIT_NODES:
        raise ValueError(f"{where}: roundabout destination must be one of {sorted(EXIT_NODES)}, "
                         f"got {destination!r}")
    kinds = [e.kind for e in events]
    if EXIT_KINDS[destination] not in kinds:
        raise ValueError(f"{where}: destination {destination!r} needs a "
                         f"{EXIT_KINDS[destination]!r} instruction")
    others = {EXIT_KINDS[d] for d in EXIT_NODES if d != destination} & set(kinds)
    if others:
        raise ValueError(f"{where}: instructions {sorted(others)} contradict destination {destination!r}")
    try:
        start = ego_start(net, p)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err
    ext = extension_m(p) > 0
    nodes = (["in_s"] if ext else []) + ["ser", "ses", "se"] + EXIT_NODES[destination]
    arm = EXIT_NODES[destination][-1]
    if ext:
        nodes.append(f"out_{[k for k, v in EXIT_ARMS.items() if v[1] == arm][0]}")
    chain = chain_lanes(net, nodes)
    chain = chain[[c[:2] for c in chain].index(start.lane_index[:2]):]
    # chain_lanes keeps the ego on the outer ring lane (the closest to the entry)
    n_arm = [c[0] for c in chain].index(EXIT_NODES[destination][-2])  # the exit arm starts here
    head, tail = chain[:n_arm], chain[n_arm:]
    k_end, s_end = locate(net, tail, p.exit_run_m)
    k_run, s_run = locate(net, tail, p.exit_run_m + RUNOUT_M)
    end_point = net.get_lane(tail[k_end]).position(s_end, 0.0)
    path = RoutePath(chain_pieces(net, head + tail[:k_run + 1], start.longitudinal, s_run), end_point)
    ring = [c for c in chain if c[0] in RING_NODES and c[1] in RING_NODES]
    last = net.get_lane(ring[-1])
    maneuvers = {"junction": lane_start_s(path, net, ring[0]),
                 "junction_exit": path.project(last.position(last.length, 0.0))[0]}
    return RoutePlan(path=path, ego_start=start, maneuvers=maneuvers, place="roundabout")


SCENARIO = Scenario(
    name="roundabout",
    destinations=tuple(EXIT_NODES),
    cruise_speed=14.0,  # the ring's curvature limits it to ~8.5 m/s (speed_profile.A_LAT)
    yield_rule="ring",
    params_type=RoundaboutParams,
    build_network=build_network,
    make_env=make_env,
    plan_route=plan_route,
    priority_nodes=RING_NODES,
    maneuver_kinds=EXIT_KINDS,
)
