"""ModelPolicy: the driving MLLM as a simulator Policy, and `build_model_policy`.

Per simulator step (10 Hz): the new frame is encoded once into the ring buffer, the T-frame window goes
through reducer -> projector -> LLM -> head, and the 10 ego-frame waypoints (WAYPOINT_DT = 0.25 s
apart) go back to the simulator's PID path (tokenbench.control). The policy reads the sensor fields of
the Observation only (rgb, bev, speed, instruction, step); `privileged` is never read.

Stochastic reducers (e.g. `random`) get a torch.Generator seeded from (policy seed, route, episode seed,
step), so an episode's reductions do not depend on which process ran it or what it ran before, and
differ between the runs (seed offsets) of a route.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tokenbench.model.build import resolve_profile
from tokenbench.model.mllm import DrivingMLLM
from tokenbench.model.stream import StreamingDriver
from tokenbench.profiles import Profile
from tokenbench.sim.spec import SENSORS, WAYPOINTS


def route_key(route: Any) -> str:
    """A stable text identity of a route (its id / name / seed attributes, else its repr)."""
    if route is None:
        return "none"
    parts = [
        f"{a}={getattr(route, a)}" for a in ("track", "id", "route_id", "name", "seed") if hasattr(route, a)
    ]
    return ";".join(parts) if parts else repr(route)


def derive_seed(*parts: Any) -> int:
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little") >> 1


class ModelPolicy:
    """A tokenbench.sim Policy driving with a DrivingMLLM."""

    privileged = False

    def __init__(self, model: DrivingMLLM, seed: int = 0, name: str | None = None) -> None:
        self.model = model.eval()
        self.driver = StreamingDriver(self.model)
        self.seed = int(seed)
        red = model.reducer
        self.name = name or (f"{red.id}@{red.budget}" if red.keeps_count else red.id)
        self._episode_seed = derive_seed(self.seed, "none")

    def reset(self, route: Any = None, episode_seed: int = 0) -> None:
        self.driver.reset()
        self._episode_seed = derive_seed(self.seed, route_key(route), int(episode_seed))

    def act(self, obs: Any) -> np.ndarray:
        rgb, bev = np.asarray(obs.rgb), np.asarray(obs.bev)
        if rgb.shape != SENSORS.rgb_shape or bev.shape != SENSORS.bev_shape:
            raise ValueError(
                f"observation rgb {rgb.shape} / bev {bev.shape} do not match the sensor spec "
                f"{SENSORS.rgb_shape} / {SENSORS.bev_shape}"
            )
        generator = None
        if self.model.reducer.stochastic:
            generator = torch.Generator().manual_seed(derive_seed(self._episode_seed, int(obs.step)))
        wp = self.driver.step(rgb, bev, float(obs.speed), str(obs.instruction), generator=generator)
        if wp.shape != (WAYPOINTS, 2) or not np.isfinite(wp).all():
            raise RuntimeError(f"{self.name}: the model produced invalid waypoints {wp.shape}")
        return wp


def llm_arguments(llm: str | Path | None) -> tuple[Path | str | None, str]:
    """`--llm` as (llm_path, llm_size): None / "base" -> the profile's proxy LLM, "large" ->
    profile.llm_large, anything else a local HF checkpoint path (frozen)."""
    if llm is None or str(llm) in ("base", "large"):
        return None, "base" if llm is None else str(llm)
    return llm, "base"


def build_model_policy(
    reducer: str = "all",
    budget: int | None = None,
    *,
    profile: str | Profile = "default",
    protocol: str = "finetune",
    weights: Path | str | None = None,
    llm: str | Path | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    replicate: int = 0,
) -> ModelPolicy:
    """The trained model for (reducer, budget) under `protocol`, wrapped as a Policy.

    weights: a weights directory; None = the profile's (tokenbench.train.weights_dir). Nothing is trained
    here: a missing checkpoint is a CheckpointError naming the `tokenbench train` command
    (`tokenbench drive` trains what is missing first: tokenbench.commands.drive).
    replicate: a training replicate S > 0 (docs/model.md "Training replicates"); 0 = the recipe's own.
    llm: see `llm_arguments`.
    """
    # imported here: training drives this policy (DAgger), so tokenbench.train imports this package
    from tokenbench.train.loading import load_mllm
    from tokenbench.train.weights_dirs import default_weights_dir

    prof = resolve_profile(profile)
    llm_path, llm_size = llm_arguments(llm)
    model = load_mllm(
        prof, reducer, budget, weights=default_weights_dir(prof) if weights is None else weights,
        llm_path=llm_path, protocol=protocol, llm_size=llm_size, replicate=replicate,
    )
    model.to(device)
    return ModelPolicy(model, seed=seed)
