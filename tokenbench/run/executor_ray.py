"""Ray executor: cells on Ray actors (optional extra: pip install 'tokenbench[ray]').

Each actor builds its evaluator (loads the model) once and evaluates many cells, one at a time, with
declared resources (`num_cpus`, and `num_gpus` with --device cuda). Results stream back to the driver,
which alone writes files, with the same resume rules as the local executor.

Fault tolerance: an actor that dies in the middle of a cell (its process killed, its node lost) surfaces
as a `RayActorError` on that cell's result; the driver kills what is left of it, starts a fresh actor
(which Ray may place on any node) and resubmits the cell, at most `max_attempts` times in all, then
records it as failed. Unlike the local pool, only the cell the dead actor was running is charged.

Environment: TOKENBENCH_* variables and SDL_VIDEODRIVER=offscreen are handed to each actor at
construction, so a cluster's workers see the same settings as the driver.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from ..errors import UsageError
from .evaluate import apply_env, drive_cell, forwarded_env, load_evaluator, one_thread_if_torch
from .executor_local import died_record
from .grid import Cell, RunConfig

INSTALL_HINT = "pip install 'tokenbench[ray]'"

OnRecord = Callable[[dict[str, Any]], None]


def import_ray() -> Any:
    """The ray module, or a UsageError saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise UsageError(
            f"--executor ray needs Ray, which is not importable here ({err}); install it with: {INSTALL_HINT}"
        ) from None
    return ray


class CellWorker:
    """The body of a Ray actor: one evaluator, many cells."""

    def __init__(self, identity: dict[str, Any], runtime: dict[str, Any], env: dict[str, str]) -> None:
        apply_env(env)
        self.evaluator: Any = None
        self.init_error = ""
        try:
            self.evaluator = load_evaluator(RunConfig.from_identity(identity), runtime)
            one_thread_if_torch()
        except Exception as err:  # reported per cell, so the run goes on
            self.init_error = f"worker start-up failed: {type(err).__name__}: {err}"

    def run(self, cell_data: dict[str, Any], attempt: int) -> dict[str, Any]:
        cell = Cell.from_dict(cell_data)
        if self.evaluator is None:
            return {"cell_id": cell.cell_id, **cell.to_dict(), "status": "failed", "error": self.init_error,
                    "attempts": attempt, "wall_s": 0.0}
        record = drive_cell(self.evaluator, cell)
        record["attempts"] = attempt
        return record


def actor_count(ray: Any, workers: int | None, cpus_per_worker: float, gpus_per_worker: float,
                cells: int) -> int:
    """--workers if given, else as many actors as the cluster's CPUs (and GPUs) allow; <= one per cell."""
    if workers:
        return max(1, min(workers, cells))
    resources = ray.cluster_resources()
    n = int(resources.get("CPU", 1) // max(cpus_per_worker, 1e-9))
    if gpus_per_worker > 0:
        n = min(n, int(resources.get("GPU", 0) // gpus_per_worker))
    if n < 1:
        raise UsageError(
            f"the Ray cluster has {resources.get('CPU', 0)} CPUs and {resources.get('GPU', 0)} GPUs: "
            f"not enough for one worker of {cpus_per_worker} CPU(s) and {gpus_per_worker} GPU(s)"
        )
    return max(1, min(n, cells))


def run_ray(
    cells: list[Cell],
    config: RunConfig,
    runtime: dict[str, Any],
    on_record: OnRecord,
    *,
    address: str | None,
    workers: int | None,
    cpus_per_worker: float = 1.0,
    gpus_per_worker: float | None = None,
    max_attempts: int = 3,
) -> None:
    """Evaluate `cells` on Ray actors; call `on_record` (in the driver) for each finished cell."""
    if not cells:
        return
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address or None, include_dashboard=False, logging_level="WARNING")
    try:
        if gpus_per_worker is None:
            gpus_per_worker = 1.0 if config.device == "cuda" else 0.0
        remote_worker = ray.remote(CellWorker).options(
            num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=0, max_task_retries=0,
        )
        identity, env = config.identity(), forwarded_env()

        def new_actor() -> Any:
            return remote_worker.remote(identity, runtime, env)

        n = actor_count(ray, workers, cpus_per_worker, gpus_per_worker, len(cells))
        idle = [new_actor() for _ in range(n)]
        pending: deque[Cell] = deque(cells)
        attempts: dict[str, int] = {}
        in_flight: dict[Any, tuple[Cell, Any]] = {}
        try:
            while pending or in_flight:
                while pending and idle:
                    actor, cell = idle.pop(), pending.popleft()
                    attempts[cell.cell_id] = attempts.get(cell.cell_id, 0) + 1
                    in_flight[actor.run.remote(cell.to_dict(), attempts[cell.cell_id])] = (cell, actor)
                ready, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in ready:
                    cell, actor = in_flight.pop(ref)
                    try:
                        record = ray.get(ref)
                    except ray.exceptions.RayActorError as err:
                        _kill(ray, actor)
                        idle.append(new_actor())
                        if attempts[cell.cell_id] >= max_attempts:
                            reason = f"the Ray worker died ({type(err).__name__})"
                            on_record(died_record(cell, attempts[cell.cell_id], reason))
                        else:
                            pending.appendleft(cell)
                        continue
                    except ray.exceptions.RayTaskError as err:  # outside drive_cell's own error handling
                        record = {"cell_id": cell.cell_id, **cell.to_dict(), "status": "failed",
                                  "error": f"RayTaskError: {str(err).splitlines()[0]}",
                                  "attempts": attempts[cell.cell_id], "wall_s": 0.0}
                    idle.append(actor)
                    on_record(record)
        finally:  # on an interrupt too: nothing keeps running on the cluster
            for actor in idle + [a for _, a in in_flight.values()]:
                _kill(ray, actor)
    finally:
        if started_here:
            ray.shutdown()


def _kill(ray: Any, actor: Any) -> None:
    try:
        ray.kill(actor, no_restart=True)
    except Exception:  # already gone
        pass
