"""RoutePath: arc length, projection and interpolation on hand-made polylines."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane

from tokenbench.sim.route_path import RoutePath, lane_piece


def test_straight_then_gap_then_straight_is_bridged():
    a = lane_piece(StraightLane([0, 0], [50, 0]), 0.0, 50.0)
    b = lane_piece(StraightLane([55, 0], [100, 0]), 0.0, 45.0)  # a 5 m gap
    path = RoutePath([a, b])
    assert path.length == pytest.approx(100.0)
    assert path.max_gap() <= 1.01
    s, lat, _ = path.project(np.array([52.0, 1.5]))
    assert s == pytest.approx(52.0) and lat == pytest.approx(1.5)  # +y is right in highway-env
    xy, heading = path.pose_at(np.array([10.0, 75.0, 500.0]))
    np.testing.assert_allclose(xy, [[10, 0], [75, 0], [100, 0]], atol=1e-9)
    assert np.allclose(heading, 0.0)


def test_arc_length_of_a_quarter_circle_and_route_end():
    lane = CircularLane([0, 0], 20.0, 0.0, np.pi / 2)
    path = RoutePath([lane_piece(lane, 0.0, lane.length)], end_point=lane.position(10.0, 0.0))
    assert path.length == pytest.approx(20 * np.pi / 2, rel=2e-3)
    assert path.route_length == pytest.approx(10.0, abs=0.05)
    k = path.curvature()
    assert np.median(k) == pytest.approx(1 / 20.0, rel=0.05)


def test_projection_with_hint_does_not_jump_to_a_far_branch():
    # a U-shaped route: out along y=0, back along y=8
    out = lane_piece(StraightLane([0, 0], [200, 0]), 0.0, 200.0)
    back = lane_piece(StraightLane([200, 8], [0, 8]), 0.0, 200.0)
    path = RoutePath([out, back])
    s, _, hint = path.project(np.array([20.0, 0.5]))
    s2, _, _ = path.project(np.array([21.0, 4.5]), hint=hint)  # nearer the way back, but far along it
    assert s2 == pytest.approx(21.0)
