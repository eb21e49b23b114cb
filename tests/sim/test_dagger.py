"""DAgger recording (tokenbench/sim/dagger.py): the learner drives, the expert's answers are recorded."""

import numpy as np
import pytest

from tokenbench.sim.collect import CollectConfig, collect, episode_plan
from tokenbench.sim.dagger import ExpertLabelledPolicy
from tokenbench.sim.episode import run_route
from tokenbench.sim.policy import StraightPolicy, straight_waypoints
from tokenbench.sim.tracks import load_track

TINY = {r.id: r for r in load_track("tiny")}


class UnprivilegedStraight(StraightPolicy):
    """The straight baseline, checking it is never handed the simulator state."""

    def act(self, obs):
        assert obs.privileged is None
        return super().act(obs)


class LoggingLabelled(ExpertLabelledPolicy):
    def reset(self, route, episode_seed: int = 0) -> None:
        super().reset(route, episode_seed=episode_seed)
        self.labels, self.driven = [], []

    def act(self, obs):
        driven = super().act(obs)
        self.labels.append(self.label.copy())
        self.driven.append(driven)
        return driven


def test_the_learner_drives_and_the_expert_is_recorded():
    policy = LoggingLabelled(UnprivilegedStraight())
    result, episode = run_route(TINY["t12"], policy, record=True)
    recorded = episode.arrays["waypoints"]
    assert np.array_equal(recorded, np.stack(policy.labels))
    cruise = policy.learner.cruise
    assert all(np.allclose(d, straight_waypoints(cruise)) for d in policy.driven)  # the learner drove
    assert not np.allclose(recorded, straight_waypoints(cruise))  # the expert's answers differ from it
    assert episode.meta["agent"] == "dagger-straight"


def test_a_privileged_learner_is_refused():
    from tokenbench.sim.expert import ExpertPolicy

    with pytest.raises(ValueError, match="must not be privileged"):
        ExpertLabelledPolicy(ExpertPolicy())


def test_collect_names_a_non_expert_driver(tmp_path):
    config = CollectConfig(track="tiny", seed=102, agent="dagger-test")
    assert episode_plan(config, 1)[0][0].startswith("dagger-test-tiny-00000-t01")
    assert CollectConfig(track="tiny").to_dict()["agent"] == "expert"
    with pytest.raises(ValueError, match="needs a policy"):
        collect(tmp_path / "d", config, 1)
    with pytest.raises(ValueError, match="needs a policy"):
        collect(tmp_path / "e", CollectConfig(track="tiny"), 1, policy=StraightPolicy())
