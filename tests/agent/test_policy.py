"""The model policy: the Policy protocol, sensors only, deterministic stochastic reducers."""

import numpy as np
import pytest

from tokenbench.agent import ModelPolicy, build_model_policy
from tokenbench.profiles import get_profile
from tokenbench.sim.policy import Observation, Policy
from tokenbench.train import ensure_trained
from tokenbench.train.checkpoints import CheckpointError
from tokenbench.train.loading import load_mllm
from tokenbench.train.synthetic import write_synthetic_episodes

P = get_profile("smoke")


class Privileged:
    def __getattr__(self, name):
        raise AssertionError(f"the model policy read privileged state ({name})")


def observations(steps, seed=0):
    rng = np.random.default_rng(seed)
    for step in range(steps):
        yield Observation(
            rgb=rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
            bev=(rng.random((3, 64, 64)) < 0.2).astype(np.uint8) * 255,
            speed=float(rng.uniform(0, 10)),
            instruction="At the intersection ahead, turn left.",
            step=step,
            privileged=Privileged(),
        )


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("agent")
    data = write_synthetic_episodes(root / "data", episodes=4, steps=16)
    return ensure_trained(
        P, ["all", "random"], "finetune", data_dir=data, weights_dir=root / "w", progress=False
    )


class FakeRoute:
    def __init__(self, rid):
        self.track, self.id, self.seed = "tiny", rid, 7


def drive(policy, route, steps=5, seed=0, episode_seed=0):
    policy.reset(route, episode_seed=episode_seed)
    return np.stack([policy.act(o) for o in observations(steps, seed)])


def test_policy_follows_the_protocol_and_returns_waypoints(weights):
    policy = build_model_policy("all", profile=P, weights=weights)
    assert isinstance(policy, Policy) and policy.privileged is False
    wps = drive(policy, FakeRoute("r0"))
    assert wps.shape == (5, 10, 2) and wps.dtype == np.float32 and np.isfinite(wps).all()


def test_stochastic_reducer_is_seeded_per_route_and_step(weights):
    a = build_model_policy("random", P.budget, profile=P, weights=weights, seed=3)
    b = build_model_policy("random", P.budget, profile=P, weights=weights, seed=3)
    first = drive(a, FakeRoute("r0"))
    drive(a, FakeRoute("r1"))  # what ran before does not matter
    np.testing.assert_array_equal(drive(a, FakeRoute("r0")), first)
    np.testing.assert_array_equal(drive(b, FakeRoute("r0")), first)
    other = build_model_policy("random", P.budget, profile=P, weights=weights, seed=4)
    assert not np.array_equal(drive(other, FakeRoute("r0")), first)
    # another run of the same route (another seed offset, so another episode seed) draws differently
    assert not np.array_equal(drive(a, FakeRoute("r0"), episode_seed=1101), first)
    np.testing.assert_array_equal(drive(a, FakeRoute("r0"), episode_seed=1101),
                                  drive(b, FakeRoute("r0"), episode_seed=1101))


def test_missing_weights_and_bad_observations_are_clear_errors(weights):
    with pytest.raises(CheckpointError, match="tokenbench train"):
        build_model_policy("tome", profile=P, weights=weights)
    with pytest.raises(ValueError, match="unknown protocol 'plugged'"):
        load_mllm(P, "all", weights=weights, protocol="plugged")
    policy = ModelPolicy(load_mllm(P, "all", weights=weights))
    policy.reset(None)
    bad = next(observations(1))
    bad.bev = bad.bev[:2]
    with pytest.raises(ValueError, match="sensor spec"):
        policy.act(bad)


def test_llm_argument_forms():
    from tokenbench.agent.policy import llm_arguments

    assert llm_arguments(None) == (None, "base")
    assert llm_arguments("base") == (None, "base")
    assert llm_arguments("large") == (None, "large")
    assert llm_arguments("/ckpt/qwen") == ("/ckpt/qwen", "base")


def test_drive_command_trains_what_is_missing_only_without_weights(monkeypatch, tmp_path):
    """`tokenbench drive` (not the agent) calls ensure_trained first when no --weights is given, and
    passes the folder it returns to the agent; with --weights it trains nothing."""
    import argparse

    import tokenbench.agent
    import tokenbench.train
    from tokenbench.commands import drive

    calls = {}

    def fake_ensure(profile, reducers, protocol, **kw):
        calls["ensure"] = (profile, reducers, protocol, kw)
        return tmp_path / "trained"

    def fake_policy(**kw):
        calls["policy"] = kw
        return object()

    monkeypatch.setattr(tokenbench.train, "ensure_trained", fake_ensure)
    monkeypatch.setattr(tokenbench.agent, "build_model_policy", fake_policy)
    args = argparse.Namespace(agent=None, reducer="random", budget=30, profile="smoke", protocol="finetune",
                              weights=None, llm="large", device="cpu", seed=0, replicate=1)
    _, config = drive.build_policy(args)
    profile, reducers, protocol, kw = calls["ensure"]
    assert (profile, reducers, protocol) == ("smoke", ["random"], "finetune")
    assert kw["budget"] == 30 and kw["llm"] is None and kw["llm_size"] == "large" and kw["replicate"] == 1
    assert calls["policy"]["weights"] == tmp_path / "trained"
    assert config["weights"] is None  # the record keeps what was asked for
    calls.clear()
    args.weights = tmp_path / "given"
    drive.build_policy(args)
    assert "ensure" not in calls and calls["policy"]["weights"] == tmp_path / "given"
