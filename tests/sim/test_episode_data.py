"""Recorded episodes are in the dataset.py format; corrupted shards are clear errors naming the file."""

import numpy as np
import pytest

from tokenbench.sim import dataset
from tokenbench.sim.episode import run_route
from tokenbench.sim.expert import ExpertPolicy
from tokenbench.sim.noise import ControlNoise, NoiseConfig
from tokenbench.sim.tracks import load_track

ROUTE = {r.id: r for r in load_track("tiny")}["t16"]


@pytest.fixture(scope="module")
def episode():
    result, ep = run_route(ROUTE, ExpertPolicy(), record=True, noise=NoiseConfig(probability=0.1))
    return result, ep


def test_record_matches_the_format_and_the_result(episode):
    result, ep = episode
    assert dataset.validate_arrays(ep.arrays, "episode") == result.steps == ep.steps
    assert ep.meta["route"] == ROUTE.id and ep.meta["track"] == "tiny" and ep.meta["instructions"]
    assert ep.instruction_at(0) in ep.meta["instructions"]
    assert np.all(np.abs(ep.arrays["action"]) <= 1.0)
    assert ep.arrays["speed"][0] == pytest.approx(25.0)


def test_write_read_round_trip_and_corruption(tmp_path, episode):
    _, ep = episode
    path = tmp_path / "episodes" / "e0.safetensors"
    sha = dataset.write_episode(path, ep.arrays, ep.meta)
    back = dataset.read_episode(path, expected_sha256=sha)
    for key in ep.arrays:
        assert np.array_equal(back.arrays[key], ep.arrays[key])
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(dataset.DatasetError, match=f"{path}.*checksum"):
        dataset.read_episode(path, expected_sha256=sha)
    path.write_bytes(bytes(data[:100]))
    with pytest.raises(dataset.DatasetError, match=str(path)):
        dataset.read_episode(path)


def test_noise_bursts_perturb_only_the_executed_action():
    noise = ControlNoise(NoiseConfig(probability=1.0, min_steps=3, max_steps=3), np.random.default_rng(0))
    action = np.array([0.1, 0.0], np.float32)
    out = [noise(action) for _ in range(3)]
    assert all(not np.array_equal(o, action) for o in out) and np.array_equal(out[0], out[2])
    assert np.array_equal(ControlNoise(NoiseConfig(), np.random.default_rng(0))(action), action)
    with pytest.raises(ValueError):
        NoiseConfig(probability=2.0)
