"""Throughput of the driving proxy: simulation + sensors, in policy steps per second, one core.

    .venv/bin/pytest benchmarks/test_sim_bench.py -s

For each track, four routes (the first route of each scenario/destination family in file order, so
freeway, intersection and roundabout are all timed) are first driven by the expert with its actions
recorded (untimed); the benchmark then replays those actions: World creation (env reset, route
path, BEV road raster from cache), env.step (2 physics substeps), RGB render + BEV raster + metric
probe every step - everything a closed-loop evaluation costs except the policy. Replay is exact
(the simulator is deterministic), so the timed states are the expert's. Median over 3 rounds after
a warm-up round, torch.set_num_threads(1). The target is >= 50 steps/s averaged over the tracks;
the expert's own planning cost is reported separately (`expert_ms_per_step`).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from tokenbench.control import WaypointController
from tokenbench.sim.episode import run_route
from tokenbench.sim.expert import ExpertPolicy
from tokenbench.sim.policy import Observation
from tokenbench.sim.tracks import TRACKS, load_track
from tokenbench.sim.world import World

TARGET_STEPS_PER_S = 50.0
MAX_STEPS = 150
RESULTS: dict[str, float] = {}


def representative(track: str, n: int = 4):
    seen, picked = set(), []
    for route in load_track(track):
        family = (route.scenario, route.destination if route.scenario != "freeway" else route.params.get(
            "start_lane") == "ramp")
        if family not in seen:
            seen.add(family)
            picked.append(route)
    return picked[:n]


def replay(jobs) -> int:
    steps = 0
    for route, actions in jobs:
        world = World(route)
        for action in actions:
            world.sense()
            world.step(action)
            steps += 1
        world.close()
    return steps


def expert_cost(route, steps: int = 60) -> float:
    """Mean expert planning time per step, ms (on the route's first steps, driving with the PID)."""
    world, expert, pid = World(route), ExpertPolicy(), WaypointController()
    spent = 0.0
    for step in range(steps):
        speed = float(world.ego.speed)
        obs = Observation(rgb=None, bev=None, speed=speed, instruction="", step=step, privileged=world)
        t0 = time.perf_counter()
        wp = expert.act(obs)
        spent += time.perf_counter() - t0
        world.step(pid.action(wp, speed))
    return 1e3 * spent / steps


@pytest.mark.parametrize("track", TRACKS)
def test_sim_and_sensors_throughput(benchmark, track):
    torch.set_num_threads(1)
    jobs = []
    for route in representative(track):
        _, episode = run_route(route, ExpertPolicy(), record=True)
        jobs.append((route, list(episode.arrays["action"][:MAX_STEPS])))
    total = sum(len(a) for _, a in jobs)
    steps = benchmark.pedantic(replay, args=(jobs,), rounds=3, iterations=1, warmup_rounds=1)
    assert steps == total
    rate = total / benchmark.stats.stats.median
    RESULTS[track] = rate
    benchmark.extra_info.update({"steps": total, "steps_per_s": rate, "routes": [r.id for r, _ in jobs],
                                 "expert_ms_per_step": expert_cost(jobs[0][0])})
    print(f"\n{track}: {total} steps over {len(jobs)} routes, {rate:.1f} policy steps/s (sim + sensors)")


def test_mean_throughput_meets_target():
    if set(RESULTS) != set(TRACKS):
        pytest.skip("run the whole file (the per-track benchmarks fill RESULTS)")
    mean = float(np.mean([RESULTS[t] for t in TRACKS]))
    print("\n" + "  ".join(f"{t} {RESULTS[t]:.1f}" for t in TRACKS) + f"  -> mean {mean:.1f} steps/s")
    assert mean >= TARGET_STEPS_PER_S, f"sim + sensors: {mean:.1f} policy steps/s < {TARGET_STEPS_PER_S}"
