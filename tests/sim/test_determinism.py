"""Same seed -> the same episode, bit for bit (sensors, labels, actions, poses); another seed differs."""

import numpy as np

from tokenbench.sim.episode import run_route
from tokenbench.sim.expert import ExpertPolicy
from tokenbench.sim.route import SEED_STRIDE, traffic_seed
from tokenbench.sim.tracks import load_track
from tokenbench.sim.world import World

ROUTE = {r.id: r for r in load_track("tiny")}["t13"]


def test_same_seed_same_arrays_bit_for_bit():
    (ra, a), (rb, b) = (run_route(ROUTE, ExpertPolicy(), record=True) for _ in range(2))
    assert ra == rb
    assert a.meta["instructions"] == b.meta["instructions"]
    for key in a.arrays:
        assert a.arrays[key].dtype == b.arrays[key].dtype
        assert np.array_equal(a.arrays[key], b.arrays[key]), key


def test_a_seed_offset_changes_the_traffic():
    a = World(ROUTE, seed_offset=0)
    b = World(ROUTE, seed_offset=1)
    assert b.traffic_seed == ROUTE.seed + SEED_STRIDE == traffic_seed(ROUTE.seed, 1)
    pos = [np.array([v.position for v in w.env.road.vehicles if v is not w.ego]) for w in (a, b)]
    assert pos[0].shape != pos[1].shape or not np.allclose(pos[0], pos[1])
    assert not np.array_equal(a.sense()[1], b.sense()[1])
