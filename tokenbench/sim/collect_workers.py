"""Collections in several worker processes, one episode per task, with the same data as `collect`.

    collect_in_workers([(out_dir, CollectConfig, episodes), ...], workers, policy_factory=None)

Every pending episode of every collection is one task; tasks start longest route first, so that no long
episode starts last and runs alone on one core while the others idle. Each episode depends only on its
route, seed offset and driver (`episode.run_route` seeds everything from the episode's traffic seed), so
the process that drives it does not matter. The parent appends each collection's manifest entries in
plan order as they become contiguous: the manifest, and hence the frame order of the data, is the same
as a one-process `collect`'s, and a killed run loses only the episodes in flight or finished out of
order (a restart drives those again).

policy_factory: None for the privileged expert, else a picklable zero-argument callable that returns
the driver in a worker (e.g. a `functools.partial` of a module-level function that builds a learner
once per process and caches it); the simulator never needs to know what it is.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from . import dataset
from .collect import CollectConfig, episode_plan, pending_episodes, record_episode

Collection = tuple[Path, CollectConfig, int]  # output directory, config, episodes wanted


def _drive(task: tuple) -> tuple[int, str, dict[str, Any]]:
    """One episode in a worker: (collection index, out, config, episodes, plan index, hash, factory)."""
    which, out, config, episodes, index, collection_hash, policy_factory = task
    item = episode_plan(config, episodes)[index]
    policy = None if policy_factory is None else policy_factory()
    return which, item[0], record_episode(out, config, item, policy, collection_hash)


def collect_in_workers(collections: Sequence[Collection], workers: int,
                       policy_factory: Callable[[], Any] | None = None, progress: bool = True,
                       desc: str = "collect") -> None:
    """Fill every collection to its episode count, in `workers` spawned processes (see module doc)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if (policy_factory is None) != all(c.agent == "expert" for _, c, _ in collections):
        raise ValueError("collect_in_workers: a policy_factory is needed exactly when the agent is not "
                         "'expert'")
    state: list[tuple[dataset.Manifest, list[str], dict[str, dict]]] = []
    tasks: list[tuple[float, tuple]] = []
    for which, (out, config, episodes) in enumerate(collections):
        manifest, todo = pending_episodes(Path(out), config, episodes)
        state.append((manifest, [eid for eid, _, _ in todo], {}))
        plan = [eid for eid, _, _ in episode_plan(config, episodes)]
        for eid, route, _ in todo:
            task = (which, Path(out), config, episodes, plan.index(eid), manifest.config_hash, policy_factory)
            tasks.append((-route.length_m, task))
    if not tasks:
        return
    tasks.sort(key=lambda t: t[0])  # stable: plan order among routes of equal length
    bar = tqdm(total=len(tasks), desc=desc, unit="ep", disable=not progress)
    with mp.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
        for which, eid, entry in pool.imap_unordered(_drive, [t for _, t in tasks], chunksize=1):
            manifest, order, finished = state[which]
            finished[eid] = entry
            while order and order[0] in finished:
                manifest.episodes.append(finished.pop(order.pop(0)))
                dataset.write_manifest(manifest)
            bar.update(1)
            bar.set_postfix(ds=f"{entry['ds']:.0f}")
        pool.close()  # the workers exit on their own; leaving the block would terminate() them
        pool.join()
    bar.close()
