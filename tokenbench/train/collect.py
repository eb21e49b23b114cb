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


def ensure_data(data_dir: Path, recipe: Recipe, progress: bool = True) -> list[Path]:
    data_dir = Path(data_dir)
    dirs = episode_dirs(data_dir)
    if dirs:
        return dirs
    from tokenbench.sim.collect import CollectConfig, collect

    d = recipe.data
    for track in d.tracks:
        print(
            f"[tokenbench train] stage 0: collecting {d.episodes} expert episodes on track {track!r} "
            f"(seed offsets from {d.seed}, noise {d.noise}) into {data_dir / track}",
            file=sys.stderr,
            flush=True,
        )
        collect(
            data_dir / track, CollectConfig(track=track, seed=d.seed, noise=d.noise), d.episodes, progress
        )
    dirs = episode_dirs(data_dir)
    if not dirs:
        raise RuntimeError(f"stage 0: the collector wrote no episodes into {data_dir}")
    return dirs


def load_all(dirs: list[Path]) -> list[Episode]:
    return [ep for d in dirs for ep in load_episodes(d)]
