"""DAgger data (Ross, Gordon & Bagnell, AISTATS 2011): a learner drives, the privileged expert labels.

Behaviour cloning only sees the states the expert visits; a cloned policy drifts into states it never
saw (close behind a slower car, off the lane centre) and has no label for them. `ExpertLabelledPolicy`
lets any learner policy drive while the expert, shown the same state, answers what it would do there;
`run_route(..., record=True)` records that answer (`label`) as the step's target waypoints instead of the
waypoints that were executed. The simulator knows nothing of models: the learner is any `Policy`.

    policy = ExpertLabelledPolicy(learner)           # learner: e.g. tokenbench.agent's model policy
    result, episode = run_route(route, policy, record=True)   # episode.arrays["waypoints"] = expert's
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .expert import ExpertPolicy
from .policy import Observation
from .route import Route


class ExpertLabelledPolicy:
    privileged = True  # the expert needs the World; the learner is handed the observation without it

    def __init__(self, learner, expert: ExpertPolicy | None = None):
        if getattr(learner, "privileged", False):
            raise ValueError("the learner of ExpertLabelledPolicy must not be privileged")
        self.learner = learner
        self.expert = expert or ExpertPolicy()
        self.name = f"dagger-{getattr(learner, 'name', type(learner).__name__)}"
        self.label: np.ndarray | None = None

    def reset(self, route: Route, episode_seed: int = 0) -> None:
        self.learner.reset(route, episode_seed=episode_seed)
        self.expert.reset(route, episode_seed=episode_seed)
        self.label = None

    def act(self, obs: Observation) -> np.ndarray:
        self.label = np.asarray(self.expert.act(obs), dtype=np.float32)
        return self.learner.act(replace(obs, privileged=None))
