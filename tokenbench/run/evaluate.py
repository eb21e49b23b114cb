"""The cell evaluator: joins the simulator, the model/agent, training and cost accounting for one cell.

An evaluator lives in one worker process, is built once from the RunConfig, and evaluates many cells:

    ev = load_evaluator(config, runtime)      # runtime: what `prepare` returned in the driver
    routes = ev.drive(cell)                   # list of RouteResult.to_dict(), one per route
    costs = ev.cost(reducer, budget)          # dict of SCHEMA cost columns (driver only, uncontended)

`drive_cell` wraps `drive` for the executors: it seeds torch from the cell, catches the error of a
failing cell (the run goes on), aggregates the routes CARLA-style (`summarize_routes`) and adds the
worker's provenance. It is the only function the executors call, so local and Ray compute the same.

The real evaluator (`TokenbenchEvaluator`) calls, lazily (imported inside its methods):
    tokenbench.train.ensure_trained(profile, reducers, protocol, progress=, workers=, budget=, replicate=)
        -> Path (driver, once per budget and training replicate with cells to drive)
    tokenbench.agent.build_model_policy(reducer, budget, profile=, protocol=, weights=, device=, seed=,
        replicate=)
    tokenbench.sim.tracks.load_track(name) -> list[Route]
    tokenbench.sim.episode.run_track(track, policy, seed=, route_ids=, progress=False) -> list[RouteResult]
    tokenbench.metrics.summarize(list[RouteResult]) -> the cell's DS / RC / IS / infractions per km
    tokenbench.cost.report.cost_row(model.build_mllm(...)) through the adapter `measure_cost` (the one
        place that changes if tokenbench.cost's API does)
    kept-token picture: tokenbench.sim.episode.run_route(record=True) with the expert, then each
        reducer's policy on the same observations, reading ctx.source_index through a forward hook

A test double is injected with TOKENBENCH_TEST_EVALUATOR="path/to/file.py:ClassName" (or
"module:ClassName"): the spec is stored in the run's configuration, so a test double's results can never
be mixed with real ones in one directory.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import math
import os
import platform
import socket
import sys
import time
import traceback
from collections import OrderedDict
from pathlib import Path
from typing import Any

from .grid import Cell, RunConfig, spread_route_indices
from .results import INFRACTION_TYPES

REAL_EVALUATOR = "tokenbench"
TEST_EVALUATOR_ENV = "TOKENBENCH_TEST_EVALUATOR"


# --------------------------------------------------------------------------------------- aggregation
def summarize_routes(routes: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's SCHEMA driving columns from its routes (RouteResult.to_dict() each).

    The aggregation is tokenbench.metrics.summarize (CARLA-leaderboard style: DS, RC, IS are means over
    routes, so mean DS != mean RC x mean IS; infractions per km = total count / km driven, floor 0.001 km).
    """
    from ..metrics import RouteResult, summarize

    if not routes:
        raise ValueError("a cell drove no routes (empty route subset?)")
    s = summarize([RouteResult.from_dict(r) for r in routes])
    for name in ("ds", "rc", "is"):
        if not math.isfinite(s[name]):
            raise ValueError(f"non-finite {name} over the routes: {s[name]}")
    per_km = dict(s["infractions_per_km"])
    out: dict[str, Any] = {
        "routes": s["routes"], "ds": s["ds"], "rc": s["rc"], "is": s["is"], "km_driven": s["km_driven"],
        "steps": s["steps"], "routes_completed": int(s["terminations"].get("route_completed", 0)),
        "terminations": json.dumps(s["terminations"], sort_keys=True),
    }
    for kind in INFRACTION_TYPES:
        out[f"{kind}_per_km"] = float(per_km.pop(kind, 0.0))
    out["other_infractions_per_km"] = json.dumps(per_km, sort_keys=True)
    return out


# --------------------------------------------------------------------------------------- provenance
def worker_provenance() -> dict[str, Any]:
    """Where and with what a cell was driven (the worker's own environment)."""
    from importlib.metadata import PackageNotFoundError, version

    from tokenbench.cost.pipeline import cpu_name

    def ver(pkg: str) -> str:
        try:
            return version(pkg)
        except PackageNotFoundError:
            return "not installed"

    return {
        "host": socket.gethostname(),
        "cpu": cpu_name(),
        "tokenbench_version": ver("tokenbench"),
        "torch_version": ver("torch"),
        "transformers_version": ver("transformers"),
        "highway_env_version": ver("highway-env"),
        "python_version": platform.python_version(),
    }


def files_hash(root: Path | None) -> str:
    """sha256 prefix over the names and contents of every file under `root` ('' if there is none)."""
    if root is None or not Path(root).exists():
        return ""
    root = Path(root)
    h = hashlib.sha256()
    paths = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    for path in paths:
        h.update(str(path.relative_to(root if root.is_dir() else root.parent)).encode())
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


def forwarded_env() -> dict[str, str]:
    """The driver's environment that workers must see: TOKENBENCH_* settings and headless rendering."""
    env = {k: v for k, v in os.environ.items() if k.startswith("TOKENBENCH_")}
    env["SDL_VIDEODRIVER"] = "offscreen"
    return env


def apply_env(env: dict[str, str]) -> None:
    """In a worker: make TOKENBENCH_* exactly the driver's (a forkserver may hold an older copy)."""
    for key in [k for k in os.environ if k.startswith("TOKENBENCH_") and k not in env]:
        del os.environ[key]
    os.environ.update(env)


# --------------------------------------------------------------------------------------- one cell
def cell_seed(cell: Cell) -> int:
    """A per-cell torch seed, so a cell's numbers do not depend on which cells its worker ran before."""
    digest = hashlib.sha256(f"{cell.cell_id}:{cell.traffic_seed}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def one_thread_if_torch() -> None:
    """Workers run one torch thread each (--workers processes on --workers cores); an evaluator that uses
    torch imports it when it is built, so this runs after construction and before any compute."""
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def drive_cell(evaluator: Any, cell: Cell) -> dict[str, Any]:
    """Evaluate one cell; never raises for a failing cell (the error is recorded, the run goes on)."""
    record: dict[str, Any] = {"cell_id": cell.cell_id, **cell.to_dict(), **worker_provenance()}
    start = time.perf_counter()
    try:
        if "torch" in sys.modules:  # seeded per cell; an evaluator that uses torch imported it when built
            sys.modules["torch"].manual_seed(cell_seed(cell))
        routes = evaluator.drive(cell)
        record.update(summarize_routes(routes))
        record["route_results"] = routes
        record["status"] = "ok"
        record["error"] = ""
    except Exception as err:  # a broken reducer or route fails its cell only
        record["status"] = "failed"
        record["error"] = f"{type(err).__name__}: {err}"
        record["traceback"] = traceback.format_exc(limit=20)
    record["wall_s"] = time.perf_counter() - start
    return record


def measure_cell_cost(evaluator: Any, reducer: str, budget: int) -> dict[str, Any]:
    """The cost record of one (reducer, budget); never raises (a failure is recorded)."""
    record: dict[str, Any] = {"reducer": reducer, "budget": budget}
    try:
        record.update(evaluator.cost(reducer, budget))
        record["cost_status"] = "ok"
        record["cost_error"] = ""
    except Exception as err:
        record["cost_status"] = "failed"
        record["cost_error"] = f"{type(err).__name__}: {err}"
        record["traceback"] = traceback.format_exc(limit=20)
    return record


# --------------------------------------------------------------------------------------- the cost adapter
def measure_cost(profile: str, reducer: str, budget: int, device: str, threads: int) -> dict[str, Any]:
    """Cost of one policy step of `reducer` at `budget`, in SCHEMA cost column names.

    The only place that knows tokenbench.cost's API (`cost.report.cost_row` on `model.build_mllm`): at
    integration only this adapter changes. Costs do not depend on the weights' values, so the model is
    built untrained (as `tokenbench cost` does); FPS is the median of 10 timed steps after 3 warm-ups.
    """
    import torch

    from ..cost.projection import PAPER_TEXT_TOKENS
    from ..cost.report import cost_row
    from ..model import build_mllm

    torch.set_num_threads(threads)
    model = build_mllm(profile, reducer=reducer, budget=budget).eval().to(device)
    row = cost_row(model, reducer=reducer, budget=budget, pipeline="model", measure_fps=True, warmup=3,
                   iters=10, paper_text_tokens=PAPER_TEXT_TOKENS)
    prov = row["provenance"]
    device_name = prov.get("cpu", "")
    if str(prov.get("device", "")).startswith("cuda"):
        device_name = torch.cuda.get_device_name(torch.device(prov["device"]))

    def tera(projection: dict[str, Any]) -> float | None:
        return projection.get("tmacs")

    return {
        "tflops": row["total_gmacs"] / 1e3,
        "llm_tflops": row["llm_gmacs_fvcore"] / 1e3,
        "tflops_llava7b": tera(row["llava7b"]),
        "tflops_tinyllava": tera(row["tinyllava"]),
        "reducer_gflops": row["reducer_gmacs"],
        "peak_memory_gb": None if row["peak_memory_mb"] is None else row["peak_memory_mb"] / 1e3,
        "fps": row["fps"],
        "latency_ms": row["latency_ms"],
        "dtype": prov.get("dtype", ""),
        "threads": prov.get("threads", threads),
        "attn_backend": prov.get("attention", ""),
        "cost_device_name": device_name,
    }


# --------------------------------------------------------------------------------------- evaluators
class TokenbenchEvaluator:
    """The real evaluator: closed-loop driving of the shared MLLM in tokenbench.sim."""

    # Policies are cached per (reducer, budget): a worker loads each model once and drives many cells.
    # Cells arrive reducer by reducer (grid order), so a few cached models are enough.
    MAX_CACHED_POLICIES = 3

    def __init__(self, config: RunConfig, runtime: dict[str, Any] | None = None) -> None:
        import torch  # noqa: F401 - loaded before the first cell, so drive_cell seeds it

        self.config = config
        self.runtime = dict(runtime or {})
        self._policies: OrderedDict[tuple[str, int, int], Any] = OrderedDict()
        self._route_ids: dict[str, list[Any] | None] = {}

    @staticmethod
    def check(config: RunConfig) -> None:
        """Before the output directory exists: every track has at least --routes-per-track routes, and
        training replicates have a DAgger round to refit."""
        if config.replicates > 1:
            from ..profiles import get_profile
            from ..train.hashes import check_replicable
            from ..train.recipe import Recipe

            check_replicable(Recipe.for_profile(get_profile(config.profile)).for_replicate(1))
        if config.routes_per_track is None:
            return
        try:
            from ..sim.tracks import load_track
        except ImportError as err:
            raise ValueError(f"the simulator's tracks are not available ({err})") from None

        for track in config.tracks:
            n = len(load_track(track))
            if config.routes_per_track > n:
                raise ValueError(f"--routes-per-track {config.routes_per_track} exceeds the {n} routes of "
                                 f"track {track!r}")

    def prepare(self, progress: bool = True, workers: int = 1, cells: list[Cell] | None = None
                ) -> dict[str, Any]:
        """Driver, once, before any worker starts: train what is missing (tokenbench.train trains a learned
        reducer per budget; a no-op when the weights exist). The recipe's own weights (replicate 0) are
        ensured for every reducer and budget (the kept-token picture drives them); a training replicate
        S > 0 only for the reducers and budgets with a cell of S still to drive (`cells`, None = every
        cell), so resuming or growing a run never retrains a replicate whose cells are all done.
        workers: processes for the training's collections and stage 3 (`tokenbench train --workers`)."""
        from .. import train

        c = self.config
        paths = []
        todo = {(cell.reducer, cell.budget, cell.replicate)
                for cell in (c.cells() if cells is None else cells)}
        common = {"progress": progress, "workers": max(1, int(workers))}

        def needed(reducer: str, budget: int, replicate: int) -> bool:
            return replicate == 0 or (reducer, budget, replicate) in todo

        for replicate in range(c.replicates):
            for budget in c.budgets:
                reduced = [r for r in c.reducers if not c.keeps_all.get(r) and needed(r, budget, replicate)]
                if reduced:
                    paths.append(train.ensure_trained(c.profile, reduced, c.protocol, budget=budget,
                                                      replicate=replicate, **common))
            keeps_all = [r for r in c.reducers
                         if c.keeps_all.get(r) and needed(r, c.total_tokens, replicate)]
            if keeps_all:  # the all-token reference
                paths.append(train.ensure_trained(c.profile, keeps_all, c.protocol, replicate=replicate,
                                                  **common))
        # What the shipped weights lack is trained into the user's folder, which also holds a copy of
        # them: that one folder then serves every cell.
        path = next((p for p in paths if not train.is_packaged(p)), paths[-1] if paths else None)
        return {"weights": str(path) if path else "", "weights_hash": files_hash(path)}

    def _policy(self, reducer: str, budget: int, replicate: int = 0) -> Any:
        key = (reducer, budget, replicate)
        if key in self._policies:
            self._policies.move_to_end(key)
        else:
            while len(self._policies) >= self.MAX_CACHED_POLICIES:
                self._policies.popitem(last=False)
            from .. import agent

            weights = self.runtime.get("weights") or None
            self._policies[key] = agent.build_model_policy(
                reducer, budget, profile=self.config.profile, protocol=self.config.protocol,
                weights=weights, device=self.config.device, seed=self.config.seed,
                replicate=replicate,
            )
        return self._policies[key]

    def route_ids(self, track: str) -> list[Any] | None:
        """`routes_per_track` routes spread over the track (grid.spread_route_indices; None = all), fixed,
        so runs and reducers are comparable."""
        if track not in self._route_ids:
            k = self.config.routes_per_track
            if k is None:
                self._route_ids[track] = None
            else:
                from ..sim.tracks import load_track

                routes = load_track(track)
                if k > len(routes):
                    raise ValueError(f"--routes-per-track {k} exceeds the {len(routes)} routes of "
                                     f"track {track!r}")
                self._route_ids[track] = [routes[i].id for i in spread_route_indices(len(routes), k)]
        return self._route_ids[track]

    def drive(self, cell: Cell) -> list[dict[str, Any]]:
        from ..sim.episode import run_track

        policy = self._policy(cell.reducer, cell.budget, cell.replicate)
        results = run_track(cell.track, policy, seed=cell.traffic_seed, route_ids=self.route_ids(cell.track),
                            progress=False)
        return [r.to_dict() for r in results]

    def cost(self, reducer: str, budget: int) -> dict[str, Any]:
        c = self.config
        return measure_cost(c.profile, reducer, budget, c.device, c.cost_threads)

    def kept_tokens(self, reducer_ids: list[str], budget: int, track: str) -> dict[str, Any]:
        """One frame of the track's first route and, per reducer, the tokens it kept there.

        The expert drives the route once (recorded); every reducer's policy is then fed the same
        observations up to step k, and a forward hook on its reducer reads `ctx.source_index` of the
        window at step k (the current frame is its last frame). Returns the plots.draw_kept_tokens input.
        """
        import numpy as np

        from ..profiles import get_profile
        from ..sim.episode import run_route
        from ..sim.expert import ExpertPolicy
        from ..sim.policy import Observation
        from ..sim.spec import SENSORS
        from ..sim.tracks import load_track

        profile = get_profile(self.config.profile)
        route = load_track(track)[0]
        _, episode = run_route(route, ExpertPolicy(), seed_offset=self.config.seed, record=True)
        arrays = episode.arrays
        k = min(profile.frames * profile.frame_stride * 2, episode.steps - 1)  # a full history window
        kept: dict[str, list[int]] = {}
        for rid in reducer_ids:
            b = self.config.total_tokens if self.config.keeps_all.get(rid) else budget
            policy = self._policy(rid, b)
            captured: dict[str, Any] = {}

            def hook(module: Any, args: tuple, kwargs: dict, output: Any, captured: dict = captured) -> None:
                captured["ctx"] = args[1] if len(args) > 1 else kwargs.get("ctx")

            handle = policy.model.reducer.register_forward_hook(hook, with_kwargs=True)
            try:
                policy.reset(route)
                for step in range(k + 1):
                    policy.act(Observation(rgb=arrays["rgb"][step], bev=arrays["bev"][step],
                                           speed=float(arrays["speed"][step]),
                                           instruction=episode.instruction_at(step), step=step))
            finally:
                handle.remove()
            index = getattr(captured.get("ctx"), "source_index", None)
            if index is None:
                raise RuntimeError(f"reducer {rid!r} left ctx.source_index unset")
            kept[rid] = [int(i) for i in np.asarray(index[0].cpu())]
        return {"bev": arrays["bev"][k], "grid": profile.grid, "T": profile.frames,
                "N": profile.tokens_per_frame, "kept": kept, "track": track, "route": route.id, "step": k,
                "ego": (SENSORS.bev_ego_row, SENSORS.bev_ego_col)}


def evaluator_spec_from_env() -> str:
    return os.environ.get(TEST_EVALUATOR_ENV, "").strip() or REAL_EVALUATOR


def resolve_evaluator_class(spec: str) -> type:
    """"tokenbench" -> TokenbenchEvaluator; "path/file.py:Name" or "package.module:Name" -> that class."""
    if spec == REAL_EVALUATOR:
        return TokenbenchEvaluator
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name:
        raise ValueError(
            f"{TEST_EVALUATOR_ENV}={spec!r}: expected 'path/file.py:ClassName' or 'module:ClassName'")
    if target.endswith(".py"):
        path = Path(target).resolve()
        if not path.is_file():
            raise ValueError(f"{TEST_EVALUATOR_ENV}={spec!r}: no file {path}")
        mod_name = f"_tokenbench_evaluator_{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"
        module = sys.modules.get(mod_name)
        if module is None:
            loader_spec = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[mod_name] = module
            loader_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    try:
        return getattr(module, name)
    except AttributeError:
        raise ValueError(f"{TEST_EVALUATOR_ENV}={spec!r}: {target} has no {name!r}") from None


def load_evaluator(config: RunConfig, runtime: dict[str, Any] | None = None) -> Any:
    return resolve_evaluator_class(config.evaluator)(config, runtime)
