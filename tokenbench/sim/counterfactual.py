"""Vehicle counterfactual: what would a policy plan in the same state with the other vehicles gone?

Does a learned driver respond to traffic, or drive from the road and its own speed? While a learner
drives (its answers are executed, so the episode is the learner's own), `VehicleCounterfactualPolicy`
asks at every step, in the same state:

    learner        the learner on the real sensors (the waypoints that drive)
    learner_free   a second copy of the learner, fed sensors rendered with every other vehicle hidden
                   (its own frame history: every frame of its window is vehicle-free); optional
    expert         the privileged expert in the real state
    expert_free    a second expert in the state with the other vehicles hidden

and logs the four answers (`StepPlans`; with `keep_frames` also the vehicle-free sensor frames, from
which a vehicle-free twin of the episode can be assembled: its frames with the expert_free labels).
The expert's difference (expert - expert_free) is how much the traffic should change the plan (braking
behind a leader, yielding, holding a lane); the learner's difference is how much it does. Static road
objects (obstacles) stay: only vehicles are hidden.

Hiding is done in place for the duration of one sensor read and one expert call
(`hidden_vehicles(world)`): `road.vehicles` becomes [ego] and is restored to the same list object, so
nothing of the simulation changes and the driven episode is exactly the learner's own (a test checks
its RouteResult against a plain run). A diagnostic, not a benchmark agent: it reads privileged state.
The simulator knows nothing of models: the learner copies are any non-privileged `Policy`.

    policy = VehicleCounterfactualPolicy(learner, learner_free)   # two copies of one learner
    result = run_route(route, policy); policy.log                  # list[StepPlans], one per step
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

from .expert import ExpertPolicy
from .policy import Observation
from .route import Route


@contextmanager
def hidden_vehicles(world) -> Iterator[None]:
    """Within the block, the road holds the ego as its only vehicle; afterwards the same list again."""
    road = world.env.road
    vehicles = road.vehicles
    road.vehicles = [world.ego]
    try:
        yield
    finally:
        road.vehicles = vehicles


@dataclass(frozen=True)
class StepPlans:
    """One step's four answers, each [10, 2] float32 ego-frame waypoints (x forward, y left, metres)."""

    step: int
    speed: float
    learner: np.ndarray
    learner_free: np.ndarray | None  # None when no learner_free was given
    expert: np.ndarray
    expert_free: np.ndarray
    rgb_free: np.ndarray | None = None  # [H, W, 3] uint8, with keep_frames
    bev_free: np.ndarray | None = None  # [3, Hb, Wb] uint8, with keep_frames


class VehicleCounterfactualPolicy:
    """Drives with `learner`; logs the four plans of the module docstring at every step."""

    privileged = True  # the experts and the hiding need the World; the learners never see it

    def __init__(self, learner, learner_free=None, expert: ExpertPolicy | None = None,
                 expert_free: ExpertPolicy | None = None, keep_frames: bool = False):
        for name, policy in (("learner", learner), ("learner_free", learner_free)):
            if getattr(policy, "privileged", False):
                raise ValueError(f"the {name} of VehicleCounterfactualPolicy must not be privileged")
        if learner is learner_free:
            raise ValueError("learner and learner_free must be two instances: each keeps its own frame "
                             "history, one of real frames and one of vehicle-free frames")
        self.learner, self.learner_free = learner, learner_free
        self.expert = expert or ExpertPolicy()
        self.expert_free = expert_free or ExpertPolicy()
        if self.expert is self.expert_free:
            raise ValueError("expert and expert_free must be two instances (the expert keeps yield state)")
        self.keep_frames = keep_frames
        self.name = f"counterfactual-{getattr(learner, 'name', type(learner).__name__)}"
        self.log: list[StepPlans] = []

    def reset(self, route: Route, episode_seed: int = 0) -> None:
        for policy in (self.learner, self.learner_free, self.expert, self.expert_free):
            if policy is not None:
                policy.reset(route, episode_seed=episode_seed)
        self.log = []

    def act(self, obs: Observation) -> np.ndarray:
        world = obs.privileged
        if world is None:
            raise ValueError("VehicleCounterfactualPolicy needs privileged state (Observation.privileged)")
        expert = np.asarray(self.expert.act(obs), dtype=np.float32)
        with hidden_vehicles(world):
            rgb, bev, _ = world.sense()
            expert_free = np.asarray(self.expert_free.act(obs), dtype=np.float32)
        learner_free = None
        if self.learner_free is not None:
            learner_free = np.asarray(self.learner_free.act(replace(obs, rgb=rgb, bev=bev, privileged=None)),
                                      dtype=np.float32)
        learner = np.asarray(self.learner.act(replace(obs, privileged=None)), dtype=np.float32)
        frames = {"rgb_free": rgb, "bev_free": bev} if self.keep_frames else {}
        self.log.append(StepPlans(step=int(obs.step), speed=float(obs.speed), learner=learner,
                                  learner_free=learner_free, expert=expert, expert_free=expert_free,
                                  **frames))
        return learner
