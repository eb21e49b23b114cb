"""One route's simulation: the scenario env, the planned route path, the sensors and the probe.

`World(route, seed_offset)` builds the scenario env, resets it with the episode's traffic seed and
places the ego at the route start. Each policy step: `sense()` gives the sensor arrays (what a
non-privileged policy may see), `step(action)` applies a highway-env action for 1 / POLICY_HZ s
(SIM_HZ / POLICY_HZ physics substeps), removes NPC wrecks (they would block junctions forever;
the ego is never removed) and returns the metric facts. Privileged policies (the expert) receive the
World itself as `Observation.privileged`.

Route plans and static BEV rasters depend only on the route, so they are cached per process.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..metrics.monitor import StepFacts
from .bev import BEVSensor, StaticRoadRaster
from .compat import check_rates, prepare_highway_env
from .probe import Probe
from .rgb import RGBCamera
from .route import Route, traffic_seed
from .scenarios import RoutePlan, get_scenario
from .spec import POLICY_HZ, SIM_HZ
from .speed_profile import free_flow_speed, free_flow_time


def route_key(route: Route) -> str:
    data = route.to_dict()
    data.pop("length_m", None)
    data.pop("description", None)
    return json.dumps(data, sort_keys=True)


@dataclass
class PlannedRoute:
    plan: RoutePlan
    params: object
    free_flow: np.ndarray  # [K] m/s
    free_flow_s: float  # free-flow driving time of the route


@lru_cache(maxsize=256)
def _planned(key: str) -> PlannedRoute:
    data = json.loads(key)
    from .route import InstructionEvent

    events = [InstructionEvent(**e) for e in data["instructions"]]
    scenario = get_scenario(data["scenario"])
    where = f"route {data['id']!r} ({data['track']})"
    params = scenario.parse_params(data["params"], where)
    net = scenario.build_network(params)
    plan = scenario.plan_route(net, params, data["destination"], events, where)
    v = free_flow_speed(plan.path, scenario.cruise_speed)
    return PlannedRoute(plan=plan, params=params, free_flow=v,
                        free_flow_s=free_flow_time(plan.path, v, plan.ego_start.speed))


def planned_route(route: Route) -> PlannedRoute:
    return _planned(route_key(route))


@lru_cache(maxsize=32)
def _static_raster(key: str) -> StaticRoadRaster:
    data = json.loads(key)
    scenario = get_scenario(data["scenario"])
    return StaticRoadRaster(scenario.build_network(scenario.parse_params(data["params"], data["id"])))


def _map_key(route: Route) -> str:
    return json.dumps({"id": route.id, "scenario": route.scenario, "params": dict(route.params)},
                      sort_keys=True)


class World:
    def __init__(self, route: Route, *, seed_offset: int = 0, sensors: bool = True):
        prepare_highway_env()
        check_rates(SIM_HZ, POLICY_HZ)
        self.route = route
        self.scenario = get_scenario(route.scenario)
        planned = planned_route(route)
        self.params = planned.params
        self.plan: RoutePlan = planned.plan
        self.path = planned.plan.path
        self.free_flow = planned.free_flow
        self.free_flow_s = planned.free_flow_s
        self.seed_offset = int(seed_offset)
        self.traffic_seed = traffic_seed(route.seed, seed_offset)
        self.env = self.scenario.make_env(planned.params, planned.plan.ego_start)
        self.env.reset(seed=self.traffic_seed)
        if int(self.env.config["simulation_frequency"]) // int(self.env.config["policy_frequency"]) != \
                SIM_HZ // POLICY_HZ:
            raise RuntimeError("env rates differ from tokenbench.sim.spec")
        self.t = 0.0
        self.steps = 0
        self.probe = Probe(self.env, self.path)
        self.rgb = RGBCamera(self.env) if sensors else None
        self.bev = BEVSensor(self.env, _static_raster(_map_key(route))) if sensors else None

    @property
    def ego(self):
        return self.env.vehicle

    @property
    def s(self) -> float:
        """Arc length of the ego along the route (projection, updated by `step`)."""
        return self.probe.s

    def sense(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(rgb [H, W, 3] uint8, bev [3, Hb, Wb] uint8, speed m/s) for the current state."""
        if self.rgb is None or self.bev is None:
            raise RuntimeError("this World was built with sensors=False")
        return self.rgb(), self.bev(), float(self.ego.speed)

    def step(self, action: np.ndarray) -> StepFacts:
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (2,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite float array [acceleration, steering], got {action!r}")
        self.env.step(action)
        self.steps += 1
        self.t = self.steps / POLICY_HZ
        facts = self.probe.facts(self.t)
        self.remove_wrecks()
        return facts

    def remove_wrecks(self) -> None:
        ego = self.ego
        road = self.env.road
        road.vehicles = [v for v in road.vehicles if v is ego or not getattr(v, "crashed", False)]

    def pose(self) -> np.ndarray:
        ego = self.ego
        return np.array([ego.position[0], ego.position[1], ego.heading], dtype=np.float32)

    def close(self) -> None:
        # not env.close(): its viewer.close() calls pygame.quit(), which would tear down the
        # renderer of any other World alive in this process
        self.env.viewer = None
