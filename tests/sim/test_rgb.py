"""The RGB camera's lane culling (tokenbench/sim/rgb.py) must not change a single pixel."""

import numpy as np
import pytest

from tokenbench.sim.rgb import RGBCamera
from tokenbench.sim.tracks import load_track
from tokenbench.sim.world import World

TINY = {r.id: r for r in load_track("tiny")}


@pytest.mark.parametrize("route_id", ["t01", "t07", "t12"])  # intersection, roundabout, freeway
def test_culled_frames_equal_full_renders(route_id):
    world = World(TINY[route_id])
    full = RGBCamera(world.env, cull=False)
    try:
        for _ in range(6):
            culled = world.rgb()
            assert np.array_equal(culled, full())
            world.step(np.zeros(2, dtype=np.float32))
    finally:
        world.close()


def test_culling_drops_lanes_out_of_view():
    world = World(TINY["t07"])
    try:
        camera = world.rgb
        visible = camera._visible_graph(np.asarray(world.ego.position, float))
        kept = sum(len(lanes) for to in visible.values() for lanes in to.values())
        assert 0 < kept < len(camera._boxes)
    finally:
        world.close()
