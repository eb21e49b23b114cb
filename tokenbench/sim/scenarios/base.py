"""What every scenario env shares: continuous control at our rates, no env observation, our termination.

Each scenario subclasses a highway-env env class with `ProxyEnvMixin` first in the MRO. The mixin
- replaces the env observation by an empty one (the sensors are ours, `sensors.py`; highway-env's
  Kinematics observation costs a pandas table per step for nothing);
- leaves termination to the metric monitor (only a crash stops the env, as the simulator stops a
  crashed ego; arrival, duration and off-road checks of the original envs are switched off);
- returns a zero reward (the benchmark never uses the env reward).

`Scenario` is the descriptor the rest of the package uses: how to build the road network without an
env (for route lengths), how to build the env, and how to plan a route's path on the network.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType

from ..spec import POLICY_HZ, SENSORS, SIM_HZ
from ..vehicles import EgoVehicle

_EMPTY = np.zeros((0,), dtype=np.float32)

EGO_CLEARANCE_M = 20.0  # NPCs spawned closer than this to the ego start are removed (as highway-env does)


class NoObservation(ObservationType):
    def space(self) -> spaces.Space:
        return spaces.Box(0.0, 0.0, shape=(0,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return _EMPTY


def base_config() -> dict[str, Any]:
    """The env config every scenario starts from (simulator-notes §2, continuous control)."""
    return {
        "action": {
            "type": "ContinuousAction",
            "longitudinal": True,
            "lateral": True,
            "acceleration_range": [-5.0, 5.0],
            "steering_range": [-np.pi / 4, np.pi / 4],
            "speed_range": [0.0, 40.0],  # no reversing when braking at standstill
            "dynamical": False,
            "clip": True,
        },
        "observation": {"type": "Kinematics"},  # replaced by NoObservation
        "simulation_frequency": SIM_HZ,
        "policy_frequency": POLICY_HZ,
        "duration": 10**6,  # the monitor's timeout ends episodes, not the env
        "offroad_terminal": False,
        "screen_width": SENSORS.rgb_shape[1],
        "screen_height": SENSORS.rgb_shape[0],
        "scaling": 1.0 / SENSORS.rgb_metres_per_pixel,
        "centering_position": [0.5, 0.5],
        "show_trajectories": False,
        "render_agent": True,
        "offscreen_rendering": True,
    }


class ProxyEnvMixin:
    """Put first in the bases of a highway-env env subclass."""

    def define_spaces(self) -> None:
        super().define_spaces()
        self.observation_type = NoObservation(self)
        self.observation_space = self.observation_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed)

    def _is_truncated(self) -> bool:
        return False


def place_ego(env, lane_index: tuple, longitudinal: float, speed: float) -> EgoVehicle:
    """Replace any ego the env created by an `EgoVehicle` at a fixed lane position (routes start there)."""
    road = env.road
    lane = road.network.get_lane(lane_index)
    for old in list(env.controlled_vehicles):
        if old in road.vehicles:
            road.vehicles.remove(old)
    ego = EgoVehicle(road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed)
    road.vehicles = [v for v in road.vehicles
                     if np.linalg.norm(v.position - ego.position) >= EGO_CLEARANCE_M]
    road.vehicles.append(ego)
    env.controlled_vehicles = [ego]
    return ego


@dataclass(frozen=True)
class EgoStart:
    lane_index: tuple[str, str, int]
    longitudinal: float
    speed: float


@dataclass
class RoutePlan:
    """A route laid out on a scenario's road network (see `route_path.RoutePath`)."""

    path: Any  # RoutePath
    ego_start: EgoStart
    maneuvers: dict[str, float] = field(default_factory=dict)  # name -> arc length s of the maneuver point
    place: str = "road"  # "freeway" | "intersection" | "roundabout"


@dataclass(frozen=True)
class Scenario:
    name: str
    destinations: tuple[str, ...]
    cruise_speed: float  # m/s the expert aims for on open road
    yield_rule: str  # "priority": RegulatedRoad lane priorities; "not_behind": yield to anyone not behind;
    # "ring": on the ring yield to ring traffic only, before it to ring traffic and anyone ahead
    params_type: type  # dataclass of the route file's `params` table
    build_network: Callable[[Any], Any]  # params -> RoadNetwork (no env needed)
    make_env: Callable[[Any, EgoStart], Any]  # (params, ego start) -> env (not reset)
    plan_route: Callable[[Any, Any, str, list], RoutePlan]  # (network, params, destination, instructions)
    priority_nodes: frozenset[str] = frozenset()  # "ring": nodes of the roads with right of way
    # destination -> the one navigation kind that names it ("left" -> "turn_left"), for scenarios whose
    # destinations differ only in that instruction (the map and the rest of the route stay); empty for
    # the freeway, whose destinations change the instruction sequence (tokenbench.sim.variants)
    maneuver_kinds: Mapping[str, str] = field(default_factory=dict)

    def parse_params(self, raw: Mapping[str, Any], where: str) -> Any:
        import dataclasses

        names = {f.name for f in dataclasses.fields(self.params_type)}
        unknown = sorted(set(raw) - names)
        if unknown:
            raise ValueError(f"{where}: unknown {self.name} params {unknown} (known: {sorted(names)})")
        try:
            params = self.params_type(**raw)
        except TypeError as err:
            raise ValueError(f"{where}: bad {self.name} params ({err})") from err
        return params
