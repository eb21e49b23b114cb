"""The LMDrive-style waypoint controller and its mapping to highway-env actions."""

import numpy as np
import pytest

from tokenbench.control import PID, ControllerConfig, PIDGains, WaypointController, control_to_action
from tokenbench.sim.policy import straight_waypoints
from tokenbench.sim.spec import WAYPOINTS


def test_pid_window_mean_integral_and_last_difference():
    pid = PID(PIDGains(kp=1.0, ki=1.0, kd=1.0, window=4))
    assert pid.step(1.0) == pytest.approx(1.0 + 0.25 + 1.0)  # window [0, 0, 0, 1]
    assert pid.step(1.0) == pytest.approx(1.0 + 0.5 + 0.0)
    pid.reset()
    assert list(pid.window) == [0.0] * 4


def test_lmdrive_gains_by_default():
    cfg = ControllerConfig()
    assert (cfg.lateral.kp, cfg.lateral.ki, cfg.lateral.kd, cfg.lateral.window) == (1.25, 0.75, 0.3, 40)
    assert (cfg.longitudinal.kp, cfg.longitudinal.ki, cfg.longitudinal.kd) == (5.0, 0.5, 1.0)
    assert cfg.max_throttle == 0.75 and cfg.brake_ratio == 1.1


def test_straight_waypoints_give_zero_steer_and_throttle_when_slow():
    throttle, steer, brake = WaypointController().control(straight_waypoints(10.0), speed=5.0)
    assert steer == 0.0 and brake == 0.0 and throttle > 0.0


def test_waypoints_at_the_ego_brake():
    throttle, steer, brake = WaypointController().control(np.zeros((WAYPOINTS, 2), np.float32), speed=8.0)
    assert (throttle, brake) == (0.0, 1.0)
    assert control_to_action(throttle, steer, brake)[0] == pytest.approx(-1.0)


def test_too_fast_brakes_and_left_waypoints_steer_left():
    wp = straight_waypoints(10.0)
    assert WaypointController().control(wp, speed=12.0)[2] == 1.0  # 12 / 10 > 1.1
    wp[:, 1] = np.linspace(0.2, 2.0, WAYPOINTS)  # drifting left (y left)
    _, steer, _ = WaypointController().control(wp, speed=10.0)
    assert steer < 0.0  # highway-env: positive steering turns right


def test_action_is_in_range_and_bad_waypoints_are_refused():
    action = WaypointController().action(straight_waypoints(30.0), speed=0.0)
    assert action.dtype == np.float32 and action.shape == (2,) and np.all(np.abs(action) <= 1.0)
    with pytest.raises(ValueError, match="shape"):
        WaypointController().action(np.zeros((3, 2)), speed=1.0)
    with pytest.raises(ValueError, match="NaN"):
        WaypointController().action(np.full((WAYPOINTS, 2), np.nan), speed=1.0)
    with pytest.raises(ValueError, match="aim time"):
        WaypointController(ControllerConfig(aim_times=(0.3, 1.0)))
