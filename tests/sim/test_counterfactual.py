"""tokenbench/sim/counterfactual.py: the same state with the other vehicles hidden."""

import numpy as np
import pytest

from tokenbench.sim.counterfactual import VehicleCounterfactualPolicy, hidden_vehicles
from tokenbench.sim.episode import run_route
from tokenbench.sim.policy import StraightPolicy
from tokenbench.sim.tracks import load_track
from tokenbench.sim.world import World

TINY = {r.id: r for r in load_track("tiny")}


class SeesVehicles(StraightPolicy):
    """Unprivileged; records how many BEV vehicle pixels each observation holds, and brakes on any
    ahead of the ego (a learner that responds to traffic through its sensors only)."""

    def reset(self, route, episode_seed: int = 0) -> None:
        super().reset(route, episode_seed=episode_seed)
        self.vehicle_pixels: list[int] = []

    def act(self, obs):
        assert obs.privileged is None
        ahead = obs.bev[0, :48, 26:38]  # the ego's lane, in front of it (ego centre at row 48, col 32)
        self.vehicle_pixels.append(int((obs.bev[0] > 0).sum()))
        wp = super().act(obs)
        return wp * 0.5 if ahead.any() else wp


def test_hidden_vehicles_leaves_only_the_ego_and_restores_the_same_list():
    world = World(TINY["t13"])  # three-lane highway: a car beside the ego from the start, no road objects
    try:
        vehicles = world.env.road.vehicles
        assert len(vehicles) > 1
        rgb, bev, _ = world.sense()
        with hidden_vehicles(world):
            assert world.env.road.vehicles == [world.ego]
            rgb_free, bev_free, _ = world.sense()
        assert world.env.road.vehicles is vehicles
        assert bev[0].any() and not bev_free[0].any()  # no road objects on this route: channel 0 empties
        assert np.array_equal(bev[1:], bev_free[1:])  # the road layers do not change
        assert not np.array_equal(rgb, rgb_free)  # the other cars are gone from the camera too
        assert np.array_equal(rgb, world.sense()[0])  # and are drawn again afterwards
    finally:
        world.close()


def test_the_driven_episode_is_the_learners_own_and_the_free_copy_sees_no_vehicles():
    policy = VehicleCounterfactualPolicy(SeesVehicles(), SeesVehicles())
    result = run_route(TINY["t12"], policy)
    alone = run_route(TINY["t12"], SeesVehicles())
    assert (result.ds, result.rc, result.steps, result.termination) == \
        (alone.ds, alone.rc, alone.steps, alone.termination)
    assert len(policy.log) == result.steps
    assert sum(policy.learner.vehicle_pixels) > 0
    assert sum(policy.learner_free.vehicle_pixels) == 0
    learner = np.stack([p.learner for p in policy.log])
    free = np.stack([p.learner_free for p in policy.log])
    assert not np.allclose(learner, free)  # the real copy braked for the cars the free copy never saw
    expert = np.stack([p.expert for p in policy.log])
    expert_free = np.stack([p.expert_free for p in policy.log])
    # the expert without traffic never plans slower than with it (IDM leaders only ever slow it down)
    assert (expert_free[:, -1, 0] >= expert[:, -1, 0] - 1e-3).all()


def test_bad_wiring_is_refused():
    learner = StraightPolicy()
    with pytest.raises(ValueError, match="two instances"):
        VehicleCounterfactualPolicy(learner, learner)

    class Privileged(StraightPolicy):
        privileged = True

    with pytest.raises(ValueError, match="must not be privileged"):
        VehicleCounterfactualPolicy(Privileged(), StraightPolicy())


def test_without_a_free_learner_and_with_kept_frames():
    policy = VehicleCounterfactualPolicy(SeesVehicles(), keep_frames=True)
    result = run_route(TINY["t13"], policy)
    assert len(policy.log) == result.steps
    assert all(p.learner_free is None for p in policy.log)
    bev_free = np.stack([p.bev_free for p in policy.log])
    assert bev_free.shape == (result.steps, 3, 64, 64) and not bev_free[:, 0].any()
    assert all(p.rgb_free.shape == (128, 128, 3) and p.rgb_free.dtype == np.uint8 for p in policy.log)
    assert VehicleCounterfactualPolicy(SeesVehicles(), SeesVehicles()).keep_frames is False
