"""Closed-loop evaluation of a policy on a track over R runs, with a resumable JSON record.

Run r uses seed offset `seed + r` for every route. With a results path, the record (config + every
finished RouteResult) is rewritten atomically after each route; rerunning the same config resumes
where it stopped, a finished record is never recomputed or overwritten, and a different config for
the same path is refused.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tokenbench.atomic import atomic_write_bytes

from ..metrics import RouteResult, summarize_runs
from .episode import policy_name, run_route
from .policy import Policy
from .tracks import load_track, select_routes

RECORD_FORMAT = "tokenbench-drive"
RECORD_VERSION = 1


class RecordMismatch(ValueError):
    """The results file belongs to a different evaluation config."""


def _load_record(path: Path, config: dict[str, Any]) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RecordMismatch(f"{path}: not valid JSON ({err}); remove it or choose another path") from err
    if record.get("format") != RECORD_FORMAT or record.get("config") != config:
        raise RecordMismatch(f"{path}: holds results of another evaluation (config {record.get('config')}); "
                             f"this one is {config}. Choose another --json path.")
    return record


def _write(path: Path, record: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(record, indent=1) + "\n").encode())


def evaluate(track: str, policy: Policy, *, seed: int = 0, runs: int = 1,
             route_ids: Iterable[str] | None = None, results_path: Path | None = None,
             agent_config: dict[str, Any] | None = None,
             progress: bool = True, on_result: Callable[[RouteResult], None] | None = None
             ) -> tuple[list[list[RouteResult]], dict[str, Any]]:
    """Run `runs` runs of the track's (selected) routes; returns per-run results and the summary."""
    if runs < 1:
        raise ValueError(f"--runs must be >= 1, got {runs}")
    routes = select_routes(load_track(track), route_ids, track)
    agent = policy_name(policy)
    config = {"track": track, "seed": seed, "runs": runs, "routes": [r.id for r in routes], "agent": agent,
              "agent_config": agent_config or {}}
    record = _load_record(results_path, config) if results_path else None
    record = record or {"format": RECORD_FORMAT, "version": RECORD_VERSION, "config": config, "results": [],
                        "complete": False}
    done = {(d["seed"], d["route_id"]): RouteResult.from_dict(d) for d in record["results"]}
    jobs = [(seed + r, route) for r in range(runs) for route in routes]
    bar = tqdm(total=len(jobs), initial=sum((s, rt.id) in done for s, rt in jobs), unit="route",
               desc=f"drive {agent} {track}", disable=not progress, leave=False)
    for offset, route in jobs:
        if (offset, route.id) in done:
            continue
        result = run_route(route, policy, seed_offset=offset)
        done[(offset, route.id)] = result
        record["results"].append(result.to_dict())
        if results_path:
            _write(results_path, record)
        if on_result:
            on_result(result)
        bar.update(1)
    bar.close()
    per_run = [[done[(seed + r, route.id)] for route in routes] for r in range(runs)]
    summary = summarize_runs(per_run)
    if results_path and not record.get("complete"):
        record["complete"] = True
        record["summary"] = summary
        _write(results_path, record)
    return per_run, summary
