"""Control noise for data collection: short bursts of perturbed control, so the data covers recoveries.

As in LBC / TCP-style data collection: while a burst is active the *executed* action is offset
(steering by +-[0.1, steer_max], acceleration by U(-accel_max, accel_max), normalised action units)
for 5-15 policy steps; the recorded label stays the expert's waypoints for the state the car is
really in. A burst starts with `probability` at each step outside a burst. Seeded, so deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NoiseConfig:
    probability: float = 0.0  # chance per step of starting a burst
    min_steps: int = 5
    max_steps: int = 15
    steer_max: float = 0.3
    accel_max: float = 0.3

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"noise probability must be in [0, 1], got {self.probability}")


class ControlNoise:
    def __init__(self, config: NoiseConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.remaining = 0
        self.offset = np.zeros(2, dtype=np.float32)

    @property
    def active(self) -> bool:
        return self.remaining > 0

    def __call__(self, action: np.ndarray) -> np.ndarray:
        cfg = self.config
        if self.remaining == 0 and cfg.probability > 0 and self.rng.uniform() < cfg.probability:
            self.remaining = int(self.rng.integers(cfg.min_steps, cfg.max_steps + 1))
            steer = self.rng.uniform(0.1, cfg.steer_max) * self.rng.choice([-1.0, 1.0])
            self.offset = np.array([self.rng.uniform(-cfg.accel_max, cfg.accel_max), steer], dtype=np.float32)
        if self.remaining == 0:
            return action
        self.remaining -= 1
        return np.clip(action + self.offset, -1.0, 1.0).astype(np.float32)
