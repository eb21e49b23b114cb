"""Stage 0: the expert's recorded episodes.

A data directory is either one collection (a manifest.json with episodes) or a parent of several, one
per track (`<data>/<track>/manifest.json`, as `tokenbench collect --out` writes them). If it holds no
episodes, the simulator's collector fills `<data>/<track>/` for every recipe track: the expert with
control-noise bursts, `episodes` per track cycling over the track's routes with seed offsets from
`seed` up (evaluation runs use offsets 0, 1, 2, ...: the default seed 100 keeps training traffic apart),
and with `DataRecipe.variants` also `<data>/variants-<track>/` (the maneuver variants of its routes).
"""

from __future__ import annotations

import sys
from pathlib import Path

from tokenbench.sim.collect import CollectConfig, collect, open_manifest
from tokenbench.sim.collect_workers import collect_in_workers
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


def recipe_collections(data_dir: Path, recipe: Recipe) -> list[tuple[Path, CollectConfig, int]]:
    """What stage 0 collects: <data>/<track>/ (the track's routes) and, with `variants`,
    <data>/variants-<track>/ (their maneuver variants), for every recipe track."""
    d = recipe.data
    out = [(data_dir / t, CollectConfig(track=t, seed=d.seed, noise=d.noise), d.episodes) for t in d.tracks]
    if d.variants:
        out += [(data_dir / f"variants-{t}", CollectConfig(track=t, seed=d.seed, noise=d.noise,
                                                           routes="variants"), d.variants)
                for t in d.tracks]
    return out


def ensure_data(data_dir: Path, recipe: Recipe, progress: bool = True, workers: int = 1) -> list[Path]:
    """The collection directories under `data_dir`. An empty directory gets every recipe collection; one
    laid out by stage 0 (a sub-directory per recipe track) gets those it lacks or that are unfinished
    (e.g. the variants after the recipe gained them); any other directory is the user's own data and is
    used as it is; a stage-0 collection made under another config raises CollectionConfigError.
    Returns the recipe's collections only (sorted), or the user's. Collected in `workers`
    processes, one episode per task, when workers > 1 (the same data, tokenbench.sim.collect_workers)."""
    data_dir = Path(data_dir)
    dirs = episode_dirs(data_dir)
    d = recipe.data
    collections = recipe_collections(data_dir, recipe)
    if dirs and not all(data_dir / t in dirs for t in d.tracks):
        return dirs  # the user's own collection(s)
    # a collection made under another config (e.g. another navigator) is refused, even a finished one
    manifests = {out: open_manifest(out, config) for out, config, _ in collections}
    todo = [c for c in collections if len(manifests[c[0]].episodes) < c[2]]
    # Exactly the recipe's collections, in sorted order (as episode_dirs lists them): others in the same
    # folder, e.g. variants a recipe without them does not use, are not read.
    wanted = sorted(c[0] for c in collections)
    if not todo:
        return wanted
    print(
        f"[tokenbench train] stage 0: collecting {d.episodes} expert episodes per track "
        f"({', '.join(d.tracks)}; seed offsets from {d.seed}, noise {d.noise})"
        + (f" and {d.variants} per track on its maneuver variants" if d.variants else "")
        + f" into {data_dir}" + (f" in {workers} processes" if workers > 1 else "")
        + f": {', '.join(c[0].name for c in todo)}",
        file=sys.stderr,
        flush=True,
    )
    if workers > 1:
        collect_in_workers(todo, workers, progress=progress, desc="stage 0: expert episodes")
    else:
        for out, config, episodes in todo:
            collect(out, config, episodes, progress)
    return wanted


def load_all(dirs: list[Path]) -> list[Episode]:
    return [ep for d in dirs for ep in load_episodes(d)]
