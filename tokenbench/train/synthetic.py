"""Small synthetic episodes in the recorded-episode format, for tests and dry runs (no simulator needed).

Each episode is a straight road whose lateral offset drifts, with a few vehicles; the "expert" waypoints
follow the road centre at the current speed and bend left/right with the instruction, so the targets
depend on what the sensors and the instruction show (a model can learn them; a constant cannot).
Arrays follow tokenbench.sim.dataset exactly (rgb [S,128,128,3], bev [S,3,64,64], ...).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tokenbench.sim.dataset import Manifest, config_hash, write_episode, write_manifest
from tokenbench.sim.spec import WAYPOINT_DT, WAYPOINTS

INSTRUCTIONS = (
    "follow the road",
    "turn left at the next intersection",
    "turn right at the next intersection",
    "change to the left lane",
    "keep your lane and slow down",
)
KINDS = ("follow_road", "turn_left", "turn_right", "change_lane_left", "follow_lane")  # bank class of each
_CURVE = {0: 0.0, 1: 0.06, 2: -0.06, 3: 0.02, 4: 0.0}


def synthetic_episode(seed: int, steps: int) -> tuple[dict[str, np.ndarray], dict]:
    rng = np.random.default_rng(seed)
    instr = int(rng.integers(len(INSTRUCTIONS)))
    bev = np.zeros((steps, 3, 64, 64), np.uint8)
    offset = float(rng.uniform(-6, 6))
    speed = np.empty(steps, np.float32)
    wps = np.empty((steps, WAYPOINTS, 2), np.float32)
    cars = rng.uniform([0, -10], [64, 10], size=(3, 2))
    v = float(rng.uniform(4, 10))
    for s in range(steps):
        offset += float(rng.normal(0, 0.2))
        v = float(np.clip(v + rng.normal(0, 0.2) - (0.3 if instr == 4 else 0.0), 0.0, 14.0))
        speed[s] = v
        centre = int(np.clip(32 + offset, 8, 56))
        bev[s, 1, :, centre - 7 : centre + 7] = 255  # drivable
        bev[s, 2, :, centre] = 255  # centre marking
        cars[:, 0] = (cars[:, 0] + 0.5) % 64
        for x, y in cars:
            r, c = int(x), int(np.clip(centre + y, 2, 61))
            bev[s, 0, max(r - 2, 0) : r + 2, c - 1 : c + 2] = 255
        t = np.arange(1, WAYPOINTS + 1) * WAYPOINT_DT
        x = v * t
        wps[s, :, 0] = x
        wps[s, :, 1] = -offset * 0.1 * t + _CURVE[instr] * x**2
    rgb = np.repeat(np.repeat(bev.transpose(0, 2, 3, 1), 2, axis=1), 2, axis=2).copy()
    arrays = {
        "rgb": rgb,
        "bev": bev,
        "speed": speed,
        "waypoints": wps,
        "instruction_index": np.zeros(steps, np.int32),
        "action": np.zeros((steps, 2), np.float32),
        "pose": np.zeros((steps, 3), np.float32),
    }
    meta = {
        "id": f"synthetic-{seed:04d}",
        "track": "synthetic",
        "route": "straight",
        "seed": seed,
        "instructions": [INSTRUCTIONS[instr]],
        "instruction_info": [
            {"text": INSTRUCTIONS[instr], "kind": KINDS[instr], "misleading": False, "notice": None}
        ],
    }
    return arrays, meta


def write_synthetic_episodes(root: Path, episodes: int = 4, steps: int = 24, seed: int = 0) -> Path:
    """Write `episodes` synthetic episodes and a manifest under `root`; returns root."""
    root = Path(root)
    config = {"source": "synthetic", "episodes": episodes, "steps": steps, "seed": seed}
    manifest = Manifest(root=root, config=config, config_hash=config_hash(config))
    for i in range(episodes):
        arrays, meta = synthetic_episode(seed * 1000 + i, steps)
        rel = f"episodes/{meta['id']}.safetensors"
        sha = write_episode(root / rel, arrays, meta)
        manifest.episodes.append(
            {
                "id": meta["id"],
                "file": rel,
                "track": meta["track"],
                "route": meta["route"],
                "seed": meta["seed"],
                "steps": steps,
                "sha256": sha,
            }
        )
    write_manifest(manifest)
    return root
