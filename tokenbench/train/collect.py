"""Stage 0: the expert's recorded episodes.

A data directory is either one collection (a manifest.json with episodes) or a parent of several, one
per track (`<data>/<track>/manifest.json`, as `tokenbench collect --out` writes them). If it holds no
episodes, the simulator's collector fills `<data>/<track>/` for every recipe track: the expert with
control-noise bursts, `episodes` per track cycling over the track's routes with seed offsets from
`seed` up (evaluation runs use offsets 0, 1, 2, ...: the default seed 100 keeps training traffic apart).
"""

from __future__ import annotations

import sys
from pathlib import Path

from tokenbench.sim.dataset import Episode, load_episodes, read_manifest

from .recipe import Recipe


def episode_dirs(data_dir: Path) -> list[Path]:
    """The collection directories under `data_dir` (itself, or its sub-directories with episodes)."""
    data_dir = Path(data_dir)
    if read_manifest(data_dir).episodes:
        return [data_dir]
    if not data_dir.is_dir():
        return []
    return sorted(p for p in data_dir.iterdir() if p.is_dir() and read_manifest(p).episodes)


def ensure_data(data_dir: Path, recipe: Recipe, progress: bool = True, workers: int = 1) -> list[Path]:
    """The collection directories under `data_dir`, collected first if there are none (in `workers`
    processes, one episode per task, when workers > 1: the same data, tokenbench.sim.collect_workers)."""
    data_dir = Path(data_dir)
    dirs = episode_dirs(data_dir)
    if dirs:
        return dirs
    from tokenbench.sim.collect import CollectConfig, collect
    from tokenbench.sim.collect_workers import collect_in_workers

    d = recipe.data
    collections = [(data_dir / t, CollectConfig(track=t, seed=d.seed, noise=d.noise), d.episodes)
                   for t in d.tracks]
    print(
        f"[tokenbench train] stage 0: collecting {d.episodes} expert episodes per track "
        f"({', '.join(d.tracks)}; seed offsets from {d.seed}, noise {d.noise}) into {data_dir}"
        + (f" in {workers} processes" if workers > 1 else ""),
        file=sys.stderr,
        flush=True,
    )
    if workers > 1:
        collect_in_workers(collections, workers, progress=progress, desc="stage 0: expert episodes")
    else:
        for out, config, episodes in collections:
            collect(out, config, episodes, progress)
    dirs = episode_dirs(data_dir)
    if not dirs:
        raise RuntimeError(f"stage 0: the collector wrote no episodes into {data_dir}")
    return dirs


def load_all(dirs: list[Path]) -> list[Episode]:
    return [ep for d in dirs for ep in load_episodes(d)]
