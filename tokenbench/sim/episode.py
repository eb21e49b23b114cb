"""The closed loop: sensors -> policy -> waypoints -> PID -> env, with the metric monitor.

`run_route(route, policy)` drives one route to its end (monitor termination) and returns a
`RouteResult`; with `record=True` it also returns the episode as a `dataset.Episode` (arrays in the
dataset.py format: rgb, bev, speed, waypoints = the policy's output, or the `label` it sets during `act`
when it has one (dagger.py: the expert's answer while a learner drives), instruction_index, action = the
executed action, pose). `run_track` runs a track's routes in file order.

Per policy step t: the sensors are read, the navigator picks the instruction text for the route
progress so far (and the ego's lane: a lane change is kept until it is done), the policy answers
waypoints, the shared controller maps them to an action (optionally perturbed by collection noise), the
env advances 0.1 s, and the monitor scores the new state.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from tqdm import tqdm

from ..control import ControllerConfig, WaypointController
from ..control.pid import check_waypoints
from ..metrics import MetricRules, RouteMonitor, RouteResult
from .dataset import Episode
from .instructions import Navigator
from .noise import ControlNoise, NoiseConfig
from .notices import detect_notice
from .policy import Observation, Policy
from .route import Route
from .spec import POLICY_HZ
from .tracks import load_track, select_routes
from .world import World

_DT = 1.0 / POLICY_HZ
HARD_STEP_LIMIT = 20_000  # a safety net far above any route's timeout


def _rng(traffic_seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(traffic_seed), stream])


def policy_name(policy: Policy) -> str:
    return str(getattr(policy, "name", type(policy).__name__))


def run_route(route: Route, policy: Policy, *, seed_offset: int = 0, record: bool = False,
              noise: NoiseConfig | None = None, controller: ControllerConfig | None = None,
              rules: MetricRules | None = None) -> RouteResult | tuple[RouteResult, Episode]:
    rules = rules or MetricRules()
    world = World(route, seed_offset=seed_offset)
    try:
        navigator = Navigator(route.instructions, world.plan, _rng(world.traffic_seed, 1))
        noise_fn = ControlNoise(noise, _rng(world.traffic_seed, 2)) if noise else None
        pid = WaypointController(controller)
        monitor = RouteMonitor(route.length_m, rules.timeout_s(world.free_flow_s), rules)
        monitor.start(world.s)
        policy.reset(route, episode_seed=world.traffic_seed)
        frames: dict[str, list] = {k: [] for k in ("rgb", "bev", "speed", "waypoints", "instruction_index",
                                                   "action", "pose")}
        texts: list[str] = []
        info: list[dict[str, Any]] = []
        index: dict[str, int] = {}
        step = 0
        while not monitor.done:
            rgb, bev, speed = world.sense()
            shown = navigator.update(world.s, step, detect_notice(world), lateral=world.probe.lateral)
            obs = Observation(rgb=rgb, bev=bev, speed=speed, instruction=shown.text, step=step,
                              privileged=world if getattr(policy, "privileged", False) else None)
            waypoints = check_waypoints(policy.act(obs))
            action = pid.action(waypoints, speed)
            if noise_fn is not None:
                action = noise_fn(action)
            if record:
                if shown.text not in index:
                    index[shown.text] = len(texts)
                    texts.append(shown.text)
                    info.append({"text": shown.text, "kind": shown.kind, "misleading": shown.misleading,
                                 "notice": shown.notice})
                frames["rgb"].append(rgb)
                frames["bev"].append(bev)
                frames["speed"].append(speed)
                label = getattr(policy, "label", None)
                frames["waypoints"].append(waypoints if label is None else check_waypoints(label))
                frames["instruction_index"].append(index[shown.text])
                frames["action"].append(action)
                frames["pose"].append(world.pose())
            facts = world.step(action)
            monitor.update(facts, _DT)
            step += 1
            if step >= HARD_STEP_LIMIT:
                monitor.stop("stopped")
        result = monitor.result(route_id=route.id, track=route.track, seed=seed_offset,
                                traffic_seed=world.traffic_seed, agent=policy_name(policy))
    finally:
        world.close()
    if not record:
        return result
    arrays = {
        "rgb": np.stack(frames["rgb"]).astype(np.uint8),
        "bev": np.stack(frames["bev"]).astype(np.uint8),
        "speed": np.asarray(frames["speed"], dtype=np.float32),
        "waypoints": np.stack(frames["waypoints"]).astype(np.float32),
        "instruction_index": np.asarray(frames["instruction_index"], dtype=np.int32),
        "action": np.stack(frames["action"]).astype(np.float32),
        "pose": np.stack(frames["pose"]).astype(np.float32),
    }
    meta = {"id": f"{route.track}-{route.id}-s{seed_offset}", "track": route.track, "route": route.id,
            "seed": seed_offset, "traffic_seed": world.traffic_seed, "instructions": texts,
            "instruction_info": info, "agent": policy_name(policy), "result": result.to_dict()}
    return result, Episode(arrays=arrays, meta=meta)


def run_track(track: str, policy: Policy, *, seed: int = 0, route_ids: Iterable[str] | None = None,
              progress: bool = True) -> list[RouteResult]:
    """Run every route of a track (or the given ids, in track order) with one seed offset."""
    routes = select_routes(load_track(track), route_ids, track)
    results = []
    bar = tqdm(routes, desc=f"{track} s{seed} {policy_name(policy)}", unit="route", disable=not progress,
               leave=False)
    for route in bar:
        result = run_route(route, policy, seed_offset=seed)
        results.append(result)
        bar.set_postfix(ds=f"{result.ds:.0f}")
    return results
