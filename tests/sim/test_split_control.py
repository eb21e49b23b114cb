"""Split control (tokenbench/sim/split_control.py): one policy's path at the other's speed."""

import numpy as np
import pytest

from tokenbench.sim.episode import run_route
from tokenbench.sim.policy import BrakePolicy, StraightPolicy, straight_waypoints
from tokenbench.sim.split_control import SplitControlPolicy, arc_lengths, retime
from tokenbench.sim.tracks import load_track

TINY = {r.id: r for r in load_track("tiny")}


def arc(radius: float, step: float, k: int = 10) -> np.ndarray:
    """k points `step` metres of arc apart on a left-hand circle of `radius` starting at the origin."""
    theta = step * np.arange(1, k + 1) / radius
    return np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=1).astype(np.float32)


def test_retime_of_a_path_by_itself_is_the_path():
    path = arc(20.0, 1.5)
    assert np.allclose(retime(path, path), path, atol=1e-5)


def test_a_straight_path_takes_the_other_speed_and_extends_past_its_end():
    slow = straight_waypoints(4.0)  # 1 m per waypoint
    fast = straight_waypoints(8.0)  # 2 m per waypoint
    out = retime(slow, fast)
    assert np.allclose(out, fast, atol=1e-5)  # beyond the slow path's 10 m, extended straight ahead
    assert np.allclose(retime(fast, slow), slow, atol=1e-5)


def test_a_curved_path_keeps_its_geometry_at_the_timing_arc_lengths():
    path, timing = arc(15.0, 2.0), straight_waypoints(6.0)  # 1.5 m per waypoint, 15 m in all < 20 m
    out = retime(path, timing)
    radius = np.linalg.norm(out - np.array([0.0, 15.0]), axis=1)
    assert np.allclose(radius, 15.0, atol=0.05)  # on the circle (chords: within a few cm)
    assert np.allclose(arc_lengths(out)[1:], arc_lengths(timing)[1:], atol=0.05)
    assert out[-1, 1] > 1.0  # it turns left as the path does, though the timing went straight


def test_a_stopped_path_is_extended_along_the_heading():
    out = retime(np.zeros((10, 2), np.float32), straight_waypoints(4.0))
    assert np.allclose(out, straight_waypoints(4.0), atol=1e-5)
    assert np.allclose(retime(straight_waypoints(4.0), np.zeros((10, 2))), 0.0)  # zero timing stops


def test_bad_waypoints_are_refused():
    with pytest.raises(ValueError, match="one shape"):
        retime(np.zeros((10, 2)), np.zeros((9, 2)))
    with pytest.raises(ValueError, match="NaN"):
        retime(np.full((10, 2), np.nan), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="path_from"):
        SplitControlPolicy(StraightPolicy(), path_from="both")


class Logged(SplitControlPolicy):
    def reset(self, route, episode_seed: int = 0) -> None:
        super().reset(route, episode_seed=episode_seed)
        self.executed = []

    def act(self, obs):
        assert obs.privileged is not None  # the expert is shown the world ...
        wp = super().act(obs)
        self.executed.append(wp)
        return wp


class UnprivilegedStraight(StraightPolicy):
    def act(self, obs):
        assert obs.privileged is None  # ... the learner never is
        return super().act(obs)


def test_the_learners_path_at_the_experts_speed_in_closed_loop():
    policy = Logged(UnprivilegedStraight(), path_from="learner")
    result = run_route(TINY["t12"], policy)
    executed = np.stack(policy.executed)
    assert np.allclose(executed[:, :, 1], 0.0)  # the straight learner's path ...
    spacing = executed[:, -1, 0]
    assert spacing.std() > 1.0  # ... at a speed that is not the learner's constant cruise
    assert result.steps == len(executed)
    assert policy.name == "straight[path=learner,speed=expert]"


def test_the_experts_path_at_a_stopped_learners_speed_does_not_move():
    policy = Logged(BrakePolicy(), path_from="expert")
    result = run_route(TINY["t12"], policy)
    assert np.allclose(np.stack(policy.executed), 0.0)
    alone = run_route(TINY["t12"], BrakePolicy())  # the brake baseline by itself drives the same episode
    assert (result.ds, result.rc, result.steps) == (alone.ds, alone.rc, alone.steps)
