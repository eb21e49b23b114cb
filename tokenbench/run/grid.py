"""The evaluation grid: `RunConfig` (what a run is) and `Cell` (one unit of closed-loop work).

A run evaluates every cell of

    reducers x budgets x replicates x tracks x runs

in closed loop. Run r of a cell drives the track's routes with traffic seed `seed + r` (SToRM, §IV-A2,
reports means over three runs). Replicate S is training replicate S of the weights (0 = the recipe's own
training; S > 0 its last DAgger round and stage 3 refitted with seed + S, docs/model.md "Training
replicates"): every replicate drives the same routes with the same traffic, so they pair run by run.
A reducer that keeps every token (`keeps_count = False`, the all-token reference) gets one budget only,
the profile's total token count T*N: its output does not depend on the budget, so a sweep would only
repeat the same work.

`RunConfig.identity()` is everything that changes a cell's numbers (grid, profile, protocol, seeds, device,
route subset, cost thread count, evaluator); its hash is stored in DIR/config.json, and an output
directory holding another identity's results is refused. How the work is executed (`--workers`,
`--executor`, `--address`) is not part of it: local and Ray give the same numbers.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

TRACKS: tuple[str, ...] = ("tiny", "short", "long")  # LangAuto-Tiny/-Short/-Long stand-ins (tokenbench.sim)
DEVICES: tuple[str, ...] = ("cpu", "cuda")


@dataclass(frozen=True)
class GridDefaults:
    """What `tokenbench run` evaluates when --tracks / --runs / --routes-per-track are not given."""

    tracks: tuple[str, ...]
    runs: int
    routes_per_track: int | None  # None = every route


# Sized so that `tokenbench run --reducers all --budget 120` stays a bounded amount of work on a 2-core
# CPU: smoke <= 2 minutes, default <= 15 minutes with the shipped weights (see docs/run.md "Defaults").
# The paper's default track is LangAuto-Long (SToRM §IV-A1) and it reports means over three runs.
PROFILE_DEFAULTS: dict[str, GridDefaults] = {
    "smoke": GridDefaults(tracks=("tiny",), runs=1, routes_per_track=2),
    "default": GridDefaults(tracks=("long",), runs=3, routes_per_track=4),
    "paper": GridDefaults(tracks=("long", "short", "tiny"), runs=3, routes_per_track=None),
}


ROUTE_SELECTION = "spread"


def spread_route_indices(n: int, k: int) -> list[int]:
    """K of a track's N routes, evenly spread over its file order (first and last included).

    Route files group routes by scenario kind (e.g. long: freeway chains, then roundabouts, then
    intersections), so the first K would all be of one kind; a spread subset covers every kind the
    track has. Fixed for a given (N, K): every reducer and run drives the same routes.
    """
    if not 1 <= k <= n:
        raise ValueError(f"cannot pick {k} of {n} routes")
    if k == 1:
        return [0]
    return [round(i * (n - 1) / (k - 1)) for i in range(k)]


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines the numbers of a run. Build with `make_config` (validated by the command)."""

    reducers: tuple[str, ...]
    budgets: tuple[int, ...]
    tracks: tuple[str, ...]
    runs: int
    seed: int
    profile: str
    protocol: str
    device: str
    routes_per_track: int | None  # None = every route; else K spread over it (spread_route_indices)
    cost_threads: int
    evaluator: str  # "tokenbench" (the real pieces) or a "file.py:Class" test double
    # total tokens T*N of the profile: the budget given to reducers that keep every token
    total_tokens: int
    # reducer id -> True if it keeps every token (identity reducer); decided once, by the driver
    keeps_all: dict[str, bool] = field(default_factory=dict)
    # training replicates 0..replicates-1 of every model (1 = the recipe's own weights only)
    replicates: int = 1

    def identity(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        if self.replicates == 1:
            del data["replicates"]  # run directories made before replicates existed keep their hashes
        data["reducers"] = list(self.reducers)
        data["budgets"] = list(self.budgets)
        data["tracks"] = list(self.tracks)
        data["keeps_all"] = dict(sorted(self.keeps_all.items()))
        if self.routes_per_track is not None:
            # Which K routes: an output directory made under the earlier "first K" rule hashes differently
            # and is refused rather than resumed with other routes.
            data["route_selection"] = ROUTE_SELECTION
        return data

    def config_hash(self) -> str:
        return config_hash(self.identity())

    def cells(self) -> list[Cell]:
        return grid_cells(self)

    def cost_keys(self) -> list[tuple[str, int]]:
        """The (reducer, budget) pairs whose cost is measured, in grid order."""
        seen: list[tuple[str, int]] = []
        for cell in self.cells():
            key = (cell.reducer, cell.budget)
            if key not in seen:
                seen.append(key)
        return seen

    @classmethod
    def from_identity(cls, data: dict[str, Any]) -> RunConfig:
        return cls(
            reducers=tuple(data["reducers"]), budgets=tuple(int(b) for b in data["budgets"]),
            tracks=tuple(data["tracks"]), runs=int(data["runs"]), seed=int(data["seed"]),
            profile=data["profile"], protocol=data["protocol"], device=data["device"],
            routes_per_track=None if data["routes_per_track"] is None else int(data["routes_per_track"]),
            cost_threads=int(data["cost_threads"]), evaluator=data["evaluator"],
            total_tokens=int(data["total_tokens"]), keeps_all=dict(data.get("keeps_all", {})),
            replicates=int(data.get("replicates", 1)),
        )


@dataclass(frozen=True, order=True)
class Cell:
    """One (reducer, budget, track, run) of one training replicate: a closed-loop pass over the track's
    routes."""

    reducer: str
    budget: int
    track: str
    run: int
    traffic_seed: int
    replicate: int = 0

    @property
    def cell_id(self) -> str:
        return cell_id(self.reducer, self.budget, self.track, self.run, self.replicate)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Cell:
        return cls(reducer=data["reducer"], budget=int(data["budget"]), track=data["track"],
                   run=int(data["run"]), traffic_seed=int(data["traffic_seed"]),
                   replicate=int(data.get("replicate", 0)))


def defaults_markdown() -> str:
    """PROFILE_DEFAULTS as a markdown table (rendered into docs/run.md)."""
    lines = ["| profile | tracks | runs | routes per track |", "|---|---|---|---|"]
    for name, d in PROFILE_DEFAULTS.items():
        routes = "all" if d.routes_per_track is None else f"{d.routes_per_track}, spread"
        lines.append(f"| `{name}` | {', '.join(d.tracks)} | {d.runs} | {routes} |")
    return "\n".join(lines) + "\n"


def cell_id(reducer: str, budget: int, track: str, run: int, replicate: int = 0) -> str:
    """Stable, human-readable id, e.g. "storm@120/long/run0", "storm@120/long/run0/replicate1" (reducer
    ids contain no '@' or '/'; replicate 0's ids are those of runs made before replicates existed)."""
    return f"{reducer}@{budget}/{track}/run{run}" + (f"/replicate{replicate}" if replicate else "")


def cost_id(reducer: str, budget: int) -> str:
    return f"{reducer}@{budget}"


def cell_budgets(config: RunConfig, reducer: str) -> tuple[int, ...]:
    """The budgets a reducer is evaluated at: the sweep, or T*N alone for a keep-everything reducer."""
    if config.keeps_all.get(reducer, False):
        return (config.total_tokens,)
    return config.budgets


def grid_cells(config: RunConfig) -> list[Cell]:
    """Every cell, in a fixed order: reducer, budget, replicate, track, run (one model's cells together,
    so a worker loads each model once)."""
    return [
        Cell(reducer=r, budget=b, track=t, run=k, traffic_seed=config.seed + k, replicate=s)
        for r in config.reducers
        for b in cell_budgets(config, r)
        for s in range(config.replicates)
        for t in config.tracks
        for k in range(config.runs)
    ]


def config_hash(identity: dict[str, Any]) -> str:
    blob = json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def identity_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human-readable differences between two identities, e.g. ["budgets: [120] -> [60, 120]"]."""
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


# Axes a finished run can grow along (`tokenbench run --grow`): a cell's numbers depend on its own
# (reducer, budget, replicate, track, run) and the rest of the identity, never on how many other cells
# the grid has, so every cell of the smaller grid is a cell of the larger one, with the same numbers.
GROWABLE_LISTS = ("reducers", "budgets", "tracks")
GROWABLE_COUNTS = ("runs", "replicates")


def growth_problems(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Why the grid of identity `new` does not contain the grid of identity `old` ([] = it does).

    `new` may add reducers, budgets, tracks, runs and training replicates; everything else (profile,
    protocol, seed, device, route subset, cost threads, evaluator, total tokens, and whether a kept
    reducer keeps every token) must be equal, since it changes the numbers of the cells already done.
    """
    old = {"replicates": 1, **old}  # identities with one replicate omit the key
    new = {"replicates": 1, **new}
    problems = []
    for key in GROWABLE_LISTS:
        dropped = [v for v in old.get(key, []) if v not in new.get(key, [])]
        if dropped:
            problems.append(f"{key}: {dropped!r} would be dropped")
    for key in GROWABLE_COUNTS:
        if int(new.get(key, 0)) < int(old.get(key, 0)):
            problems.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r} (a grid can only grow)")
    old_keeps, new_keeps = old.get("keeps_all", {}), new.get("keeps_all", {})
    changed = sorted(r for r in old_keeps if r in new_keeps and old_keeps[r] != new_keeps[r])
    if changed:
        problems.append(f"keeps_all: changed for {changed!r}")
    fixed = (set(old) | set(new)) - set(GROWABLE_LISTS) - set(GROWABLE_COUNTS) - {"keeps_all"}
    problems += identity_diff({k: old.get(k) for k in fixed}, {k: new.get(k) for k in fixed})
    return problems


def parse_int_list(text: str, what: str) -> tuple[int, ...]:
    """"30,60,120" -> (30, 60, 120); raises ValueError naming `what` and the bad item."""
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(not s for s in items):
        raise ValueError(f"{what}: empty item in {text!r} (expected a comma-separated list of integers)")
    out: list[int] = []
    for s in items:
        try:
            value = int(s)
        except ValueError:
            raise ValueError(f"{what}: {s!r} is not an integer") from None
        if value not in out:
            out.append(value)
    return tuple(out)


def parse_name_list(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    """"tiny,long" -> ("tiny", "long"); unknown names raise ValueError listing the allowed ones."""
    items = [s.strip() for s in str(text).split(",")]
    out: list[str] = []
    for s in items:
        if not s:
            raise ValueError(f"{what}: empty item in {text!r}")
        if s not in allowed:
            raise ValueError(f"unknown {what} {s!r} (choose from {', '.join(allowed)})")
        if s not in out:
            out.append(s)
    return tuple(out)
