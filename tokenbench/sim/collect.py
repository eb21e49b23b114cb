"""Expert data collection into the dataset.py format, resumable and config-checked.

Episode i of a collection drives route i mod R of the track (R routes, file order) with seed offset
`seed + i // R`, so repeated cycles over the routes get distinct traffic. The expert drives with
collection noise (`noise.py`); the recorded waypoints are the expert's labels.

Resumability: the manifest is rewritten atomically after every finished episode (episode file first,
then the manifest), so a run killed at any point loses at most the episode in progress; a restart
skips every episode already in the manifest and never rewrites its file. The collection config is
hashed into the manifest; the same directory with a different config is refused.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from . import dataset
from .episode import run_route
from .expert import ExpertPolicy
from .instructions import NAVIGATOR_VERSION
from .noise import NoiseConfig
from .policy import Policy
from .spec import POLICY_HZ, SENSORS, SIM_HZ, WAYPOINT_DT, WAYPOINTS
from .tracks import load_track, track_file
from .variants import maneuver_variants

ROUTE_SETS = ("track", "variants")


class CollectionConfigError(ValueError):
    """The output directory holds a collection made with a different config."""


@dataclass(frozen=True)
class CollectConfig:
    track: str
    seed: int = 0
    noise: float = 0.02
    # who drives: "expert", or a name for the policy passed to `collect` (e.g. "dagger-<weights hash>",
    # dagger.py), which is part of the config hash and prefixes the episode ids
    agent: str = "expert"
    # which routes: "track" = the track's own, "variants" = their maneuver variants (variants.py:
    # training data in which the instruction, not the junction, tells where to go)
    routes: str = "track"

    def __post_init__(self) -> None:
        if self.routes not in ROUTE_SETS:
            raise ValueError(f"unknown route set {self.routes!r} (choose from {', '.join(ROUTE_SETS)})")

    def to_dict(self) -> dict[str, Any]:
        routes_sha = hashlib.sha256(track_file(self.track).read_bytes()).hexdigest()[:16]
        out = {"track": self.track, "seed": self.seed, "noise": self.noise, "agent": self.agent,
               "routes_sha256": routes_sha, "format_version": dataset.VERSION,
               "sim_hz": SIM_HZ, "policy_hz": POLICY_HZ, "waypoints": WAYPOINTS, "waypoint_dt": WAYPOINT_DT,
               "rgb_shape": list(SENSORS.rgb_shape), "bev_shape": list(SENSORS.bev_shape),
               "navigator": NAVIGATOR_VERSION}
        if self.routes != "track":  # hashed only when not the default: older collections keep theirs
            out["routes"] = self.routes
        return out

    def route_list(self) -> list:
        return load_track(self.track) if self.routes == "track" else maneuver_variants(self.track)


def episode_plan(config: CollectConfig, episodes: int) -> list[tuple[str, Any, int]]:
    """(episode id, route, seed offset) for episodes 0..episodes-1.

    Ids: "<track>-<i>-<route>-s<offset>"; "<agent>-<track>-..." for other drivers; "variants-<track>-..."
    for maneuver variants (they sort after the track collections' ids, so adding them never changes
    which of those episodes an every-k-th held-out split picks).
    """
    routes = config.route_list()
    plan = []
    for i in range(episodes):
        route = routes[i % len(routes)]
        offset = config.seed + i // len(routes)
        prefix = config.track if config.agent == "expert" else f"{config.agent}-{config.track}"
        if config.routes == "variants":
            prefix = f"variants-{prefix}"
        plan.append((f"{prefix}-{i:05d}-{route.id}-s{offset}", route, offset))
    return plan


def open_manifest(out: Path, config: CollectConfig) -> dataset.Manifest:
    cfg = config.to_dict()
    digest = dataset.config_hash(cfg)
    manifest = dataset.read_manifest(out)
    if manifest.episodes or manifest.config_hash:
        if manifest.config_hash != digest:
            diff = {k: (manifest.config.get(k), cfg.get(k)) for k in sorted(set(cfg) | set(manifest.config))
                    if manifest.config.get(k) != cfg.get(k)}
            raise CollectionConfigError(
                f"{out / 'manifest.json'}: this directory holds a collection made with another config "
                f"(hash {manifest.config_hash}, this run {digest}; differing (theirs, ours): {diff}). "
                "Use another --out directory.")
        for entry in manifest.episodes:
            path = out / entry["file"]
            if not path.is_file():
                raise dataset.DatasetError(f"{path}: listed in the manifest but missing")
    manifest.config, manifest.config_hash = cfg, digest
    return manifest


def record_episode(out: Path, config: CollectConfig, item: tuple[str, Any, int], policy: Policy | None = None,
                   collection: str = "") -> dict[str, Any]:
    """Drive one planned episode (`episode_plan` item) and write its file; returns its manifest entry.

    The manifest is not touched: `collect` (or a parent process gathering episodes from workers)
    appends the entry, in plan order, once the file is written.
    """
    eid, route, offset = item
    driver = ExpertPolicy() if policy is None else policy
    result, episode = run_route(route, driver, seed_offset=offset, record=True,
                                noise=NoiseConfig(probability=config.noise))
    meta = {**episode.meta, "id": eid, "collection": collection}
    rel = f"episodes/{eid}.safetensors"
    sha = dataset.write_episode(Path(out) / rel, episode.arrays, meta)
    return {"id": eid, "file": rel, "track": route.track, "route": route.id, "seed": offset,
            "traffic_seed": result.traffic_seed, "steps": int(episode.steps), "sha256": sha, "ds": result.ds,
            "termination": result.termination}


def pending_episodes(out: Path, config: CollectConfig, episodes: int) -> tuple[dataset.Manifest, list]:
    """The manifest (config-checked) and the plan items it does not list yet, in plan order."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    manifest = open_manifest(Path(out), config)
    done = manifest.ids()
    return manifest, [item for item in episode_plan(config, episodes) if item[0] not in done]


def collect(out: Path, config: CollectConfig, episodes: int, progress: bool = True,
            policy: Policy | None = None) -> dataset.Manifest:
    """Collect until the directory holds `episodes` episodes of this config; returns the manifest.

    policy: who drives when `config.agent` is not "expert" (e.g. dagger.ExpertLabelledPolicy); its
    recorded waypoints are its `label` when it sets one.
    """
    if (policy is None) != (config.agent == "expert"):
        raise ValueError(f"collect: agent {config.agent!r} needs a policy exactly when it is not 'expert'")
    manifest, todo = pending_episodes(out, config, episodes)
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"collect {config.track}", unit="ep",
               disable=not progress)
    for item in todo:
        entry = record_episode(out, config, item, policy, manifest.config_hash)
        manifest.episodes.append(entry)
        dataset.write_manifest(manifest)
        bar.update(1)
        bar.set_postfix(ds=f"{entry['ds']:.0f}")
    bar.close()
    return manifest
