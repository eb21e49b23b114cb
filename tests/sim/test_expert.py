"""The expert drives a representative subset of routes cleanly and ignores the instruction text."""

import numpy as np
import pytest

from tokenbench.sim.episode import run_route
from tokenbench.sim.expert import ExpertPolicy
from tokenbench.sim.policy import BrakePolicy, Observation, Policy, StraightPolicy, make_policy
from tokenbench.sim.spec import WAYPOINT_DT, WAYPOINTS
from tokenbench.sim.tracks import load_track
from tokenbench.sim.world import World

ROUTES = {r.id: r for t in ("tiny", "short") for r in load_track(t)}


# one route per maneuver family: left turn, right turn, roundabout, lane change, merge, exit
@pytest.mark.parametrize("route_id", ["t04", "t06", "t07", "t12", "t14", "s14"])
def test_expert_completes_representative_routes(route_id):
    result = run_route(ROUTES[route_id], ExpertPolicy())
    assert result.termination == "route_completed", result
    assert result.ds >= 90.0


def test_expert_ignores_the_instruction_text():
    world = World(ROUTES["t12"])
    outs = []
    for text in ("Change to the left lane.", "Turn right at the next intersection.", ""):
        expert = ExpertPolicy()
        obs = Observation(rgb=None, bev=None, speed=world.ego.speed, instruction=text, step=0,
                          privileged=world)
        outs.append(expert.act(obs))
    assert all(np.array_equal(outs[0], o) for o in outs[1:])
    assert outs[0].shape == (WAYPOINTS, 2) and outs[0].dtype == np.float32
    assert outs[0][0, 0] == pytest.approx(world.ego.speed * WAYPOINT_DT, rel=0.2)  # ~current speed ahead
    with pytest.raises(ValueError, match="privileged"):
        ExpertPolicy().act(Observation(rgb=None, bev=None, speed=1.0, instruction="", step=0))


def test_policies_follow_the_protocol_and_baselines_output_the_documented_waypoints():
    for name in ("expert", "straight", "brake"):
        assert isinstance(make_policy(name), Policy)
    assert ExpertPolicy.privileged and not StraightPolicy.privileged and not BrakePolicy.privileged
    obs = Observation(rgb=None, bev=None, speed=12.0, instruction="", step=0)
    straight = StraightPolicy()
    straight.reset(ROUTES["t01"])
    wp = straight.act(obs)
    np.testing.assert_allclose(wp[:, 0], 12.0 * WAYPOINT_DT * np.arange(1, WAYPOINTS + 1))
    assert np.all(wp[:, 1] == 0)
    assert np.all(BrakePolicy().act(obs) == 0)
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("autopilot")


def test_non_privileged_policies_never_see_the_simulator():
    seen = []

    class Spy(StraightPolicy):
        def act(self, obs):
            seen.append(obs.privileged)
            assert obs.rgb.shape == (128, 128, 3) and obs.bev.shape == (3, 64, 64) and obs.instruction
            return super().act(obs)

    run_route(ROUTES["t12"], Spy())
    assert seen and all(p is None for p in seen)
