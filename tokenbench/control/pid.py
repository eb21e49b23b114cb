"""Waypoint -> control with two PID controllers, after LMDrive (`lmdriver_agent.py:control_pid`).

Every agent (the expert included) drives through this module, so the policies differ only in the
waypoints they output. Input: float32 [WAYPOINTS, 2] future waypoints in the ego frame (x forward,
y left, metres), WAYPOINT_DT seconds apart (waypoint k is at (k+1) * WAYPOINT_DT), and the speed.

LMDrive's rule, in time rather than waypoint indices (its waypoints are 0.5 s apart, ours 0.25 s):

- desired speed = distance between the waypoints at 0.5 s and 1.0 s / 0.5 s  (LMDrive: 2 * |wp0 - wp1|)
- aim = mean of the waypoints at 0.5 s and 1.0 s; heading error = angle of the aim to the right of
  straight ahead / 90 deg, zeroed at standstill (so the integral does not wind up while stopped)
- steer = clip(lateral PID(heading error), -1, 1) * steer_scale
- throttle = clip(longitudinal PID(clip(desired - speed, 0, clip_delta)), 0, max_throttle)
- brake = 1 (and throttle = 0) if desired < brake_speed or speed / desired > brake_ratio
- PID: integral = mean over a window of `window` errors (initialised with zeros), derivative =
  last difference (LMDrive's / TCP's `PIDController`).

Gains are LMDrive's (lateral K_P 1.25, K_I 0.75, K_D 0.3; longitudinal K_P 5.0, K_I 0.5, K_D 1.0;
windows 40; max throttle 0.75, clip_delta 0.35, brake ratio 1.1, brake speed 0.1 m/s). One constant
is changed: LMDrive multiplies steer by 0.8 for a CARLA car (70 deg max steering, 2.87 m wheelbase);
highway-env's kinematic bicycle has +-45 deg of steering and an effective wheelbase of 5 m (yaw rate
= v sin(beta) / (L/2), beta = atan(tan(delta)/2)), so the same curvature needs 70/45 * 5/2.87 = 2.7x
more normalised steer. `steer_scale` = 0.8 * 2.7 = 2.17 keeps LMDrive's closed-loop behaviour in
curvature terms; with 0.8 the ego drifts wide in the intersection's 9 m-radius right turn.

Mapping to highway-env's ContinuousAction [acceleration, steering] in [-1, 1]: acceleration =
(3 throttle - 5 brake) m/s^2 over the +-5 m/s^2 range (simulator-notes §2), and steering = steer
(positive steers right in both CARLA and highway-env; the ego frame's y is left, hence the sign in
the heading error).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..sim.spec import WAYPOINT_DT, WAYPOINTS

THROTTLE_ACCEL = 3.0  # m/s^2 at full throttle
BRAKE_DECEL = 5.0  # m/s^2 at full brake
ACCEL_RANGE = 5.0  # ContinuousAction acceleration_range is [-5, 5]


@dataclass(frozen=True)
class PIDGains:
    kp: float
    ki: float
    kd: float
    window: int = 40


@dataclass(frozen=True)
class ControllerConfig:
    lateral: PIDGains = field(default_factory=lambda: PIDGains(1.25, 0.75, 0.3, 40))
    longitudinal: PIDGains = field(default_factory=lambda: PIDGains(5.0, 0.5, 1.0, 40))
    aim_times: tuple[float, float] = (0.5, 1.0)  # seconds ahead of the two waypoints LMDrive uses
    steer_scale: float = 0.8 * (70.0 / 45.0) * (5.0 / 2.87)
    max_throttle: float = 0.75
    clip_delta: float = 0.35
    brake_speed: float = 0.1
    brake_ratio: float = 1.1


class PID:
    """LMDrive's PIDController: windowed-mean integral, last-difference derivative."""

    def __init__(self, gains: PIDGains):
        self.gains = gains
        self.window: deque[float] = deque([0.0] * gains.window, maxlen=gains.window)

    def reset(self) -> None:
        self.window = deque([0.0] * self.gains.window, maxlen=self.gains.window)

    def step(self, error: float) -> float:
        self.window.append(float(error))
        integral = float(np.mean(self.window)) if len(self.window) >= 2 else 0.0
        derivative = self.window[-1] - self.window[-2] if len(self.window) >= 2 else 0.0
        g = self.gains
        return g.kp * float(error) + g.ki * integral + g.kd * derivative


def _index_at(t: float) -> int:
    k = int(round(t / WAYPOINT_DT)) - 1
    if not 0 <= k < WAYPOINTS or abs((k + 1) * WAYPOINT_DT - t) > 1e-6:
        raise ValueError(f"aim time {t} s is not a waypoint time (multiples of {WAYPOINT_DT} s up to "
                         f"{WAYPOINTS * WAYPOINT_DT} s)")
    return k


def control_to_action(throttle: float, steer: float, brake: float) -> np.ndarray:
    """CARLA-style (throttle, steer, brake) -> highway-env [acceleration, steering] in [-1, 1]."""
    acc = THROTTLE_ACCEL * throttle - BRAKE_DECEL * brake
    return np.clip(np.array([acc / ACCEL_RANGE, steer], dtype=np.float32), -1.0, 1.0)


def check_waypoints(waypoints: np.ndarray) -> np.ndarray:
    wp = np.asarray(waypoints, dtype=np.float32)
    if wp.shape != (WAYPOINTS, 2):
        raise ValueError(f"waypoints must have shape [{WAYPOINTS}, 2] (ego frame x forward, y left), "
                         f"got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("waypoints contain NaN or inf")
    return wp


class WaypointController:
    """Stateful (the PID windows): call `reset()` at the start of every route."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = config or ControllerConfig()
        self.lateral = PID(self.config.lateral)
        self.longitudinal = PID(self.config.longitudinal)
        self._a, self._b = (_index_at(t) for t in self.config.aim_times)
        self._dt = self.config.aim_times[1] - self.config.aim_times[0]

    def reset(self) -> None:
        self.lateral.reset()
        self.longitudinal.reset()

    def control(self, waypoints: np.ndarray, speed: float) -> tuple[float, float, float]:
        """(throttle in [0, max], steer in [-1, 1], brake in {0, 1}) for ego-frame waypoints."""
        cfg = self.config
        wp = check_waypoints(waypoints).astype(np.float64)
        a, b = wp[self._a], wp[self._b]
        desired = float(np.linalg.norm(b - a)) / self._dt
        aim = (a + b) / 2.0
        angle = float(np.degrees(np.arctan2(-aim[1], aim[0]))) / 90.0  # right of straight ahead
        if speed < 0.01:
            angle = 0.0
        steer = float(np.clip(self.lateral.step(angle), -1.0, 1.0)) * cfg.steer_scale
        steer = float(np.clip(steer, -1.0, 1.0))
        brake = desired < cfg.brake_speed or speed / max(desired, 1e-6) > cfg.brake_ratio
        delta = float(np.clip(desired - speed, 0.0, cfg.clip_delta))
        throttle = float(np.clip(self.longitudinal.step(delta), 0.0, cfg.max_throttle))
        if brake:
            return 0.0, steer, 1.0
        return throttle, steer, 0.0

    def action(self, waypoints: np.ndarray, speed: float) -> np.ndarray:
        """highway-env action [acceleration, steering] in [-1, 1], float32 [2]."""
        throttle, steer, brake = self.control(waypoints, speed)
        return control_to_action(throttle, steer, brake)
