"""highway-env 1.12 workarounds the driving proxy depends on (simulator-notes §6, pitfalls 2-6).

Each fix is applied here once, and each has a test in tests/sim/test_pitfalls.py that fails if the
pitfall comes back:

1. `SDL_VIDEODRIVER=dummy` renders all-black frames (highway_env/envs/common/graphics.py:63): we force
   `offscreen` before pygame starts and refuse to run on `dummy`.
2. `MergeEnv._rewards` / `RoundaboutEnv._rewards` evaluate `action in [0, 2]`, which raises on a
   ContinuousAction array; `_info` calls them every step. A guarded wrapper passes a dummy scalar.
3. The physics only runs `sim_hz // policy_hz` substeps per policy step, so a rate that is not a
   multiple silently slows the world down: `check_rates` asserts it.
4. `IntersectionEnv._make_vehicles` writes DISTANCE_WANTED etc. onto the `other_vehicles_type` *class*,
   which changes every later IDM vehicle in the process: intersections use `IntersectionIDMVehicle`,
   an empty subclass that absorbs those writes (see `vehicles.py`).
5. SDL (pygame, under highway-env's renderer) installs SIGTERM / SIGINT handlers that turn the signal
   into a quit event nobody reads, so a process that has rendered ignores SIGTERM: a
   `multiprocessing.Pool` of rendering workers then hangs on exit (its `terminate()` waits for workers
   that never die; measured: 4 of 8 two-worker pools; pygame-ce issue #897). We set the SDL hint
   `SDL_NO_SIGNAL_HANDLERS=1` before pygame starts (the pools also close and join their workers).
"""

from __future__ import annotations

import os

from .spec import POLICY_HZ, SIM_HZ

_PATCH_FLAG = "_tokenbench_scalar_action_guard"


def ensure_offscreen_rendering() -> None:
    """Select SDL's offscreen driver (`dummy` makes highway-env skip drawing entirely: black frames) and
    keep SDL's signal handlers out, so that SIGTERM still ends a process that renders (pitfall 5)."""
    if os.environ.get("SDL_VIDEODRIVER") == "dummy":
        raise RuntimeError(
            "SDL_VIDEODRIVER=dummy makes highway-env render black frames; use SDL_VIDEODRIVER=offscreen"
        )
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")


def check_rates(sim_hz: int = SIM_HZ, policy_hz: int = POLICY_HZ) -> int:
    """Substeps per policy step; raise if the simulation rate is not a multiple of the policy rate."""
    if sim_hz <= 0 or policy_hz <= 0 or sim_hz % policy_hz != 0:
        raise ValueError(
            f"simulation rate {sim_hz} Hz must be a positive multiple of the policy rate {policy_hz} Hz "
            "(highway-env runs sim_hz // policy_hz substeps, so any remainder slows the physics down)"
        )
    return sim_hz // policy_hz


def _guard_scalar_action(method):
    """Wrap an env `_rewards(action)` that only understands discrete (scalar) actions."""

    def _rewards(self, action):
        if action is not None and not isinstance(action, (int, float)) and hasattr(action, "__len__"):
            action = -1  # matches no discrete lane-change action; the env reward is unused here
        return method(self, action)

    setattr(_rewards, _PATCH_FLAG, True)
    _rewards.__wrapped__ = method
    return _rewards


def patch_continuous_rewards() -> None:
    """Apply the `_rewards` guard to merge and roundabout envs (idempotent: applied once per class)."""
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    for cls in (MergeEnv, RoundaboutEnv):
        current = cls.__dict__["_rewards"]
        if not getattr(current, _PATCH_FLAG, False):
            cls._rewards = _guard_scalar_action(current)


def prepare_highway_env() -> None:
    """Everything that must happen before the first env is built (cheap to call again)."""
    ensure_offscreen_rendering()
    check_rates()
    patch_continuous_rewards()
