"""Each highway-env pitfall the proxy works around (simulator-notes §6); each test fails if it returns."""

import os
import subprocess
import sys

import numpy as np
import pytest
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.vehicle.behavior import IDMVehicle

from tokenbench.sim import compat
from tokenbench.sim.scenarios import get_scenario
from tokenbench.sim.tracks import load_track
from tokenbench.sim.vehicles import EGO_COLOR, IntersectionIDMVehicle, ProxyIDMVehicle
from tokenbench.sim.world import World

TINY = {r.id: r for r in load_track("tiny")}


def test_dummy_sdl_driver_is_refused(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    with pytest.raises(RuntimeError, match="black frames"):
        compat.ensure_offscreen_rendering()


def test_a_process_that_rendered_still_dies_on_sigterm():
    """Pitfall 5: without SDL_NO_SIGNAL_HANDLERS, SDL swallows SIGTERM and the process sleeps on."""
    code = (
        "import os, signal, time\n"
        "from tokenbench.sim.tracks import load_track\n"
        "from tokenbench.sim.world import World\n"
        "World(load_track('tiny')[0]).sense()\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(3)\n"
        "print('survived SIGTERM')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert "survived" not in done.stdout and done.returncode == -15, done.stderr[-2000:]


def test_frames_are_not_black_and_the_ego_is_green():
    world = World(TINY["t07"])
    rgb, bev, _ = world.sense()
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 3
    green = np.all(rgb == np.array(EGO_COLOR, np.uint8), axis=-1)
    rows, cols = np.nonzero(green)
    assert green.sum() >= 8 and abs(rows.mean() - 64) < 6 and abs(cols.mean() - 64) < 6  # centred
    assert bev.shape == (3, 64, 64) and set(np.unique(bev)) <= {0, 255}


def test_the_cli_turns_dummy_into_offscreen():
    code = ("import contextlib, io, os\n"
            "os.environ['SDL_VIDEODRIVER'] = 'dummy'\n"
            "from tokenbench.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
            "    main(['drive', '--track', 'nowhere', '--agent', 'brake'])\n"
            "print(os.environ['SDL_VIDEODRIVER'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "offscreen"
    assert "dummy renders black frames" in out.stderr


def test_rewards_guard_is_applied_once_and_continuous_merge_and_roundabout_step():
    compat.patch_continuous_rewards()
    first = MergeEnv.__dict__["_rewards"]
    compat.patch_continuous_rewards()
    assert MergeEnv.__dict__["_rewards"] is first
    assert not getattr(first.__wrapped__, compat._PATCH_FLAG, False)  # wraps the original, not itself
    action_cfg = {"action": {"type": "ContinuousAction"}}
    for cls in (MergeEnv, RoundaboutEnv):
        env = cls(config=action_cfg)
        env.step(np.array([0.1, 0.0], np.float32))
        assert "lane_change_reward" in env._rewards(np.array([0.1, 0.0]))


def test_rates_must_be_multiples():
    assert compat.check_rates(20, 10) == 2
    with pytest.raises(ValueError, match="multiple"):
        compat.check_rates(15, 10)
    world = World(TINY["t12"])
    assert world.env.config["simulation_frequency"] // world.env.config["policy_frequency"] == 2


def test_no_hidden_renders(monkeypatch):
    world = World(TINY["t07"])
    calls = []
    original = EnvViewer.display
    monkeypatch.setattr(EnvViewer, "display", lambda self: (calls.append(1), original(self))[1])
    for _ in range(5):
        world.sense()
        world.step(np.array([0.0, 0.0], np.float32))
    assert len(calls) == 5  # one per sensed frame, none in the substeps
    assert world.env.enable_auto_render is False


def test_intersection_class_writes_do_not_leak():
    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    World(TINY["t01"])
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before
    assert IntersectionIDMVehicle.DISTANCE_WANTED == 7
    assert ProxyIDMVehicle.__dict__.get("DISTANCE_WANTED") is None


def test_roundabout_route_bridges_lane_gaps_and_the_expert_stays_on_road():
    world = World(TINY["t09"])  # third exit: entry gap, two ring-to-ring joints, exit gap
    assert world.path.max_gap() <= 1.1
    from tokenbench.control import WaypointController
    from tokenbench.sim.expert import ExpertPolicy
    from tokenbench.sim.policy import Observation

    expert, pid = ExpertPolicy(), WaypointController()
    off_road = 0
    for step in range(110):
        obs = Observation(rgb=None, bev=None, speed=world.ego.speed, instruction="", step=step,
                          privileged=world)
        facts = world.step(pid.action(expert.act(obs), world.ego.speed))
        off_road += not facts.on_road
    assert world.s > 60.0 and off_road == 0


def test_npc_wrecks_are_removed_but_not_the_ego():
    world = World(TINY["t01"])
    npc = next(v for v in world.env.road.vehicles if v is not world.ego)
    npc.crashed = True
    world.step(np.array([0.0, 0.0], np.float32))
    assert npc not in world.env.road.vehicles and world.ego in world.env.road.vehicles
    world.ego.crashed = True
    world.remove_wrecks()
    assert world.ego in world.env.road.vehicles


def test_no_reversing_ego_or_npcs():
    world = World(TINY["t12"])
    x0 = float(world.ego.position[0])
    for _ in range(80):
        world.step(np.array([-1.0, 0.0], np.float32))  # full brake, far past standstill
    assert world.ego.speed >= 0.0 and float(world.ego.position[0]) >= x0
    assert ProxyIDMVehicle.MIN_SPEED == 0.0 and IntersectionIDMVehicle.MIN_SPEED == 0.0
    speed_range = world.env.config["action"]["speed_range"]
    assert speed_range[0] == 0.0


def test_scenario_envs_use_our_ego_and_no_env_termination():
    for rid in ("t01", "t07", "t14"):
        world = World(TINY[rid])
        assert type(world.ego).__name__ == "EgoVehicle"
        assert world.env._is_truncated() is False
        assert get_scenario(TINY[rid].scenario).name == TINY[rid].scenario
    assert os.environ["SDL_VIDEODRIVER"] == "offscreen"
