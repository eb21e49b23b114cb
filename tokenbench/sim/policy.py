"""The policy interface every agent implements, and the two trivial baselines.

A policy sees an `Observation` per policy step (10 Hz) and returns future waypoints: float32
[WAYPOINTS, 2] in the ego frame (x forward, y left, metres), WAYPOINT_DT seconds apart. The shared
controller (`tokenbench.control`) turns them into highway-env actions, so agents differ only in
their waypoints. Only a policy with `privileged = True` (the expert) gets the simulator state in
`Observation.privileged`; every other policy gets None there and sees only the sensors, its speed
and the instruction text.

Baselines:
- `straight`: steer 0 and hold the speed the ego starts with (read from the speedometer at step 0,
  at least 5 m/s): waypoints straight ahead, speed * t apart (the PID then steers exactly 0);
- `brake`: always brake: every waypoint at the ego's position (desired speed 0 -> full brake).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .route import Route
from .spec import WAYPOINT_DT, WAYPOINTS


@dataclass
class Observation:
    rgb: np.ndarray  # uint8 [H, W, 3]
    bev: np.ndarray  # uint8 [3, Hb, Wb]
    speed: float  # m/s
    instruction: str
    step: int
    privileged: object | None = None  # the World, only for privileged policies


@runtime_checkable
class Policy(Protocol):
    privileged: bool

    # `episode_seed` identifies the episode (the traffic seed of route + seed offset), so a stochastic
    # policy can draw differently in every run of a route yet the same in a rerun of the same episode.
    def reset(self, route: Route, episode_seed: int = 0) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...


def straight_waypoints(speed: float) -> np.ndarray:
    t = WAYPOINT_DT * np.arange(1, WAYPOINTS + 1, dtype=np.float32)
    return np.stack([speed * t, np.zeros_like(t)], axis=1).astype(np.float32)


class StraightPolicy:
    privileged = False
    name = "straight"

    MIN_SPEED = 5.0

    def __init__(self) -> None:
        self.cruise: float | None = None

    def reset(self, route: Route, episode_seed: int = 0) -> None:
        self.cruise = None

    def act(self, obs: Observation) -> np.ndarray:
        if self.cruise is None:
            self.cruise = max(float(obs.speed), self.MIN_SPEED)
        return straight_waypoints(self.cruise)


class BrakePolicy:
    privileged = False
    name = "brake"

    def reset(self, route: Route, episode_seed: int = 0) -> None:
        pass

    def act(self, obs: Observation) -> np.ndarray:
        return np.zeros((WAYPOINTS, 2), dtype=np.float32)


def make_policy(name: str) -> Policy:
    """A baseline or the expert by name ('expert', 'straight', 'brake'; 'expert-visible': the expert
    perceiving only what the model's sensors show, a diagnostic of how much its privileged view adds)."""
    from .expert import ExpertConfig, ExpertPolicy

    def visible_expert() -> ExpertPolicy:
        policy = ExpertPolicy(ExpertConfig(sensor_view=True))
        policy.name = "expert-visible"
        return policy

    policies = {"expert": ExpertPolicy, "straight": StraightPolicy, "brake": BrakePolicy,
                "expert-visible": visible_expert}
    if name not in policies:
        raise ValueError(f"unknown policy {name!r} (choose from {', '.join(policies)})")
    return policies[name]()
