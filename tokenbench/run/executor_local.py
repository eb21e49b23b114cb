"""Local executor: a pool of worker processes, each building its evaluator (the model) once.

Cells are handed out one at a time per worker (at most `workers` in flight), so when a worker process
dies in the middle of a cell (killed, out of memory, a segfault in native code) the driver knows which
cells were in flight: the pool is rebuilt and those cells are retried, each at most `max_attempts` times
in all, then recorded as failed. (The dead worker cannot be told apart from its healthy neighbour, so
every in-flight cell is charged one attempt.) Results stream back to the driver through `on_record`; only
the driver writes files.

Workers are forked from a `forkserver` (a clean process that has imported torch but never run it):
forking the driver itself, which has run torch's thread pools, can deadlock in OpenMP, and `spawn`
would pay the imports again for every worker and every rebuilt pool. Each worker uses one torch
thread (--workers processes on --workers cores), which is also what keeps a 2-core machine from
stalling (docs cost-measurement §5).

`workers == 0` evaluates in the driver process, serially (debugging, tests).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from .evaluate import apply_env, drive_cell, forwarded_env, load_evaluator, one_thread_if_torch
from .grid import Cell, RunConfig

OnRecord = Callable[[dict[str, Any]], None]

_EVALUATOR: Any = None
_INIT_ERROR: str = ""


def _exit_with_driver(driver_pid: int) -> None:
    """A daemon thread that ends this worker when the driver is gone (killed): otherwise an orphaned worker
    would finish its cell, whose result nobody can record, on a core a rerun needs. (Its parent is the
    forkserver, which outlives the driver as long as any worker does, hence the driver's pid.)"""
    import psutil

    try:
        driver = psutil.Process(driver_pid)
    except psutil.NoSuchProcess:
        os._exit(1)

    def watch() -> None:
        while True:
            try:
                if not driver.is_running() or driver.status() == psutil.STATUS_ZOMBIE:
                    break
            except psutil.NoSuchProcess:
                break
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-driver", daemon=True).start()


def _init_worker(identity: dict[str, Any], runtime: dict[str, Any], env: dict[str, str],
                 driver_pid: int) -> None:
    global _EVALUATOR, _INIT_ERROR
    _exit_with_driver(driver_pid)
    apply_env(env)
    try:
        _EVALUATOR = load_evaluator(RunConfig.from_identity(identity), runtime)
        one_thread_if_torch()
    except Exception as err:  # reported per cell, so the pool itself stays usable
        _INIT_ERROR = f"worker start-up failed: {type(err).__name__}: {err}"


def _run_cell(cell_data: dict[str, Any], attempt: int) -> dict[str, Any]:
    cell = Cell.from_dict(cell_data)
    if _EVALUATOR is None:
        return {"cell_id": cell.cell_id, **cell.to_dict(), "status": "failed", "error": _INIT_ERROR,
                "attempts": attempt, "wall_s": 0.0}
    record = drive_cell(_EVALUATOR, cell)
    record["attempts"] = attempt
    return record


def died_record(cell: Cell, attempts: int, reason: str) -> dict[str, Any]:
    return {"cell_id": cell.cell_id, **cell.to_dict(), "status": "failed", "attempts": attempts,
            "error": f"{reason} in the middle of the cell on each of {attempts} attempts; giving up",
            "wall_s": 0.0}


def run_serial(cells: list[Cell], config: RunConfig, runtime: dict[str, Any], on_record: OnRecord) -> None:
    evaluator = load_evaluator(config, runtime)
    one_thread_if_torch()
    for cell in cells:
        record = drive_cell(evaluator, cell)
        record["attempts"] = 1
        on_record(record)


def run_local(
    cells: list[Cell],
    config: RunConfig,
    runtime: dict[str, Any],
    on_record: OnRecord,
    *,
    workers: int,
    max_attempts: int = 3,
) -> None:
    """Evaluate `cells` on `workers` processes; call `on_record` (in the driver) for each finished cell."""
    if workers == 0:
        run_serial(cells, config, runtime, on_record)
        return
    pending: deque[Cell] = deque(cells)
    attempts: dict[str, int] = {}
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["torch", "tokenbench.run.evaluate"])
    while pending:
        size = min(workers, len(pending))
        pool = ProcessPoolExecutor(max_workers=size, mp_context=ctx, initializer=_init_worker,
                                   initargs=(config.identity(), runtime, forwarded_env(), os.getpid()))
        in_flight: dict[Future, Cell] = {}
        broken = False
        try:
            while pending or in_flight:
                while pending and len(in_flight) < size and not broken:
                    cell = pending[0]
                    attempt = attempts.get(cell.cell_id, 0) + 1
                    try:
                        future = pool.submit(_run_cell, cell.to_dict(), attempt)
                    except BrokenProcessPool:  # a worker died since the last result: nothing ran
                        broken = True
                        break
                    pending.popleft()
                    attempts[cell.cell_id] = attempt
                    in_flight[future] = cell
                if not in_flight:
                    break
                done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
                for fut in done:
                    cell = in_flight.pop(fut)
                    try:
                        on_record(fut.result())
                    except BrokenProcessPool:
                        broken = True
                        if attempts[cell.cell_id] >= max_attempts:
                            on_record(died_record(cell, attempts[cell.cell_id], "a worker process died"))
                        else:
                            pending.appendleft(cell)
                if broken and not in_flight:
                    break
        except BaseException:
            _shutdown_now(pool)
            raise
        if broken:
            _shutdown_now(pool)
        else:
            pool.shutdown(wait=True)


def _shutdown_now(pool: ProcessPoolExecutor) -> None:
    """Stop the pool and its worker processes now (an interrupt, or a broken pool whose survivors linger)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=2)
        if proc.is_alive():  # SDL (pygame, under highway-env) turns SIGTERM into a quit event it ignores
            proc.kill()
            proc.join(timeout=5)
