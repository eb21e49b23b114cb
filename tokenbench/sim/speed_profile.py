"""Free-flow speed along a route: what an unhindered careful driver would do on the empty road.

v(s) = min(lane speed limit, scenario cruise speed, sqrt(A_LAT / curvature)), then a backward pass
so the car can slow down for curves at B_COMFORT. Used by the expert (its speed target) and for the
route timeout (the free-flow driving time, with a forward pass from the start speed at A_FORWARD).
"""

from __future__ import annotations

import numpy as np

A_LAT = 3.0  # m/s^2, comfortable lateral acceleration
B_COMFORT = 2.5  # m/s^2
A_FORWARD = 1.5  # m/s^2
V_MIN = 2.0  # m/s, never plan slower than this on free road


def free_flow_speed(path, cruise: float) -> np.ndarray:
    """Speed target [K] at each path sample, m/s."""
    curvature = np.maximum(path.curvature(), 1e-6)
    v = np.minimum(np.minimum(path.speed_limit, cruise), np.sqrt(A_LAT / curvature))
    v = np.maximum(v, V_MIN)
    ds = np.diff(path.s)
    for i in range(v.shape[0] - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * B_COMFORT * ds[i]))
    return v


def free_flow_time(path, v: np.ndarray, v_start: float) -> float:
    """Seconds to drive the route (to `path.route_length`) at the free-flow speed, from v_start."""
    ds = np.diff(np.minimum(path.s, path.route_length))
    v = v.copy()
    v[0] = min(v[0], max(v_start, V_MIN))
    for i in range(1, v.shape[0]):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * A_FORWARD * ds[i - 1]))
    v_mid = np.maximum((v[1:] + v[:-1]) / 2, V_MIN)
    return float(np.sum(ds / v_mid))
