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


def test_sensor_view_is_the_bev_field_or_the_rgb_field():
    from tokenbench.sim.expert import in_sensor_view

    origin = np.zeros(2)
    assert in_sensor_view(np.array([47.0, 0.0]), origin, 0.0)  # BEV: 48 m ahead
    assert not in_sensor_view(np.array([49.0, 0.0]), origin, 0.0)
    assert in_sensor_view(np.array([-20.0, 0.0]), origin, 0.0)  # behind: the RGB's 32 m, not the BEV's 15
    assert not in_sensor_view(np.array([-33.0, 0.0]), origin, 0.0)
    assert in_sensor_view(np.array([40.0, 20.0]), origin, 0.0) and not in_sensor_view(
        np.array([40.0, 33.0]), origin, 0.0)  # 33 m to the side, 40 ahead: outside both
    # the BEV turns with the ego (heading pi/2: "ahead" is world +y), the RGB does not
    assert in_sensor_view(np.array([0.0, 45.0]), origin, np.pi / 2)
    assert not in_sensor_view(np.array([45.0, 0.0]), origin, np.pi / 2)


def test_the_visible_expert_perceives_a_subset_and_still_drives():
    from tokenbench.sim.expert import ExpertConfig, in_sensor_view

    world = World(next(r for r in load_track("long") if r.id == "l04"))  # cars 64 and 67 m away at the start
    try:
        full = ExpertPolicy()._nearby(world)
        seen = ExpertPolicy(ExpertConfig(sensor_view=True))._nearby(world)
        ego = world.ego
        assert {id(o) for o in seen} <= {id(o) for o in full}
        hidden = [o for o in full if all(o is not s for s in seen)]
        assert hidden and not any(in_sensor_view(o.position, ego.position, ego.heading) for o in hidden)
    finally:
        world.close()
    policy = make_policy("expert-visible")
    assert policy.name == "expert-visible" and policy.config.sensor_view
    assert run_route(ROUTES["t12"], policy).termination == "route_completed"
