"""On-disk format of recorded driving episodes (written by `tokenbench collect`, read by training).

A data directory holds

    manifest.json                  index of finished episodes (rewritten atomically after each one)
    episodes/<episode_id>.safetensors

Each episode file is a safetensors file (never a pickle) with these tensors, S = number of steps:

    rgb                uint8   [S, H, W, 3]      ego-centred top-down render   (spec.SENSORS.rgb_shape)
    bev                uint8   [S, C, Hb, Wb]    BEV raster                    (spec.SENSORS.bev_shape)
    speed              float32 [S]               ego speed, m/s (a sensor: the speedometer)
    waypoints          float32 [S, WAYPOINTS, 2] expert's target waypoints, ego frame (x fwd, y left), m
    instruction_index  int32   [S]               index into meta["instructions"] of the text shown
    action             float32 [S, 2]            action applied to the env ([acceleration, steering], [-1, 1])
    pose               float32 [S, 3]            world x, y, heading — privileged, for analysis only

and one metadata entry "meta": a JSON object with at least
    id, track, route, seed, instructions (list of str), format_version.

`manifest.json`:
    {"format": "tokenbench-episodes", "version": 1, "config": {...}, "config_hash": "...",
     "episodes": [{"id", "file", "track", "route", "seed", "steps", "sha256"}, ...]}
    (`tokenbench collect` adds "traffic_seed", "ds" and "termination" to each entry, and to the episode
    meta "traffic_seed", "agent", "instruction_info" (kind / misleading / notice per text) and "result".)

Every reader checks what it reads and raises `DatasetError` naming the file, so a corrupted shard is
a clear error, never a silent wrong shape.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from tokenbench.atomic import atomic_path, atomic_write_bytes

from .spec import SENSORS, WAYPOINTS

FORMAT = "tokenbench-episodes"
VERSION = 1

# name -> (dtype, shape after the step axis; None = any size)
EPISODE_ARRAYS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "rgb": (np.dtype(np.uint8), SENSORS.rgb_shape),
    "bev": (np.dtype(np.uint8), SENSORS.bev_shape),
    "speed": (np.dtype(np.float32), ()),
    "waypoints": (np.dtype(np.float32), (WAYPOINTS, 2)),
    "instruction_index": (np.dtype(np.int32), ()),
    "action": (np.dtype(np.float32), (2,)),
    "pose": (np.dtype(np.float32), (3,)),
}
REQUIRED_META = ("id", "track", "route", "seed", "instructions")


class DatasetError(ValueError):
    """A data file is missing, corrupted or does not match the format; the message names the file."""


@dataclass
class Episode:
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    path: Path | None = None

    @property
    def steps(self) -> int:
        return int(self.arrays["speed"].shape[0])

    def instruction_at(self, step: int) -> str:
        return self.meta["instructions"][int(self.arrays["instruction_index"][step])]


@dataclass
class Manifest:
    root: Path
    config: dict[str, Any] = field(default_factory=dict)
    config_hash: str = ""
    episodes: list[dict[str, Any]] = field(default_factory=list)

    def ids(self) -> set[str]:
        return {e["id"] for e in self.episodes}

    def paths(self) -> list[Path]:
        return [self.root / e["file"] for e in self.episodes]


def config_hash(config: dict[str, Any]) -> str:
    """Stable short hash of a JSON-serialisable config (sorted keys)."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]




def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def validate_arrays(arrays: dict[str, np.ndarray], where: str) -> int:
    """Check names, dtypes and shapes; return the step count. Raises DatasetError naming `where`."""
    missing = sorted(set(EPISODE_ARRAYS) - set(arrays))
    if missing:
        raise DatasetError(f"{where}: missing arrays {missing}")
    steps = None
    for name, (dtype, tail) in EPISODE_ARRAYS.items():
        a = arrays[name]
        if a.dtype != dtype:
            raise DatasetError(f"{where}: array {name!r} has dtype {a.dtype}, expected {dtype}")
        if tuple(a.shape[1:]) != tuple(tail):
            raise DatasetError(
                f"{where}: array {name!r} has shape {a.shape}, expected [S, {', '.join(map(str, tail))}]"
            )
        if steps is None:
            steps = a.shape[0]
        elif a.shape[0] != steps:
            raise DatasetError(f"{where}: array {name!r} has {a.shape[0]} steps, others have {steps}")
    if not steps:
        raise DatasetError(f"{where}: episode has no steps")
    return int(steps)


def write_episode(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    """Validate and write one episode atomically; return its sha256."""
    path = Path(path)
    validate_arrays(arrays, str(path))
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{path}: meta is missing {missing}")
    n_instr = len(meta["instructions"])
    idx = arrays["instruction_index"]
    if idx.min() < 0 or idx.max() >= n_instr:
        raise DatasetError(f"{path}: instruction_index out of range for {n_instr} instructions")
    meta = {**meta, "format_version": VERSION}
    with atomic_path(path) as tmp:
        save_file({k: np.ascontiguousarray(arrays[k]) for k in EPISODE_ARRAYS}, tmp,
                  metadata={"meta": json.dumps(meta)})
    return _sha256(path)


def read_episode(path: Path, expected_sha256: str | None = None) -> Episode:
    """Read and validate one episode file. Raises DatasetError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: episode file not found")
    if expected_sha256 is not None and _sha256(path) != expected_sha256:
        raise DatasetError(f"{path}: checksum mismatch (the file is corrupted or was replaced)")
    try:
        arrays = load_file(str(path))
        from safetensors import safe_open

        with safe_open(str(path), framework="np") as fh:
            raw_meta = (fh.metadata() or {}).get("meta")
    except (SafetensorError, OSError, ValueError) as err:
        raise DatasetError(f"{path}: not a readable safetensors episode ({err})") from err
    if raw_meta is None:
        raise DatasetError(f"{path}: no 'meta' entry in the safetensors metadata")
    try:
        meta = json.loads(raw_meta)
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: 'meta' is not valid JSON ({err})") from err
    validate_arrays(arrays, str(path))
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{path}: meta is missing {missing}")
    return Episode(arrays=arrays, meta=meta, path=path)


def read_manifest(root: Path) -> Manifest:
    """Read `root/manifest.json`; a missing file gives an empty manifest."""
    root = Path(root)
    path = root / "manifest.json"
    if not path.exists():
        return Manifest(root=root)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from err
    if data.get("format") != FORMAT or data.get("version") != VERSION:
        raise DatasetError(f"{path}: not a {FORMAT} v{VERSION} manifest")
    return Manifest(root=root, config=data.get("config", {}), config_hash=data.get("config_hash", ""),
                    episodes=list(data.get("episodes", [])))


def write_manifest(manifest: Manifest) -> None:
    """Rewrite the manifest atomically (a crash leaves the previous version intact)."""
    data = {"format": FORMAT, "version": VERSION, "config": manifest.config,
            "config_hash": manifest.config_hash, "episodes": manifest.episodes}
    atomic_write_bytes(manifest.root / "manifest.json", (json.dumps(data, indent=1) + "\n").encode())


def load_episodes(root: Path, verify: bool = True) -> list[Episode]:
    """Every episode listed in the manifest, validated (checksums too when `verify`)."""
    manifest = read_manifest(root)
    if not manifest.episodes:
        raise DatasetError(f"{Path(root) / 'manifest.json'}: no episodes (run `tokenbench collect`)")
    return [read_episode(manifest.root / e["file"], e.get("sha256") if verify else None)
            for e in manifest.episodes]
