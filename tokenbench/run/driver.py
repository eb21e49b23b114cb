"""The run itself, in the driver process: prepare, cost phase, closed-loop phase, derived files, report.

    1. create DIR (config.json) -- the command has already validated everything and checked DIR
       (on --grow, config.json takes the larger grid; the finished cells stay as they are)
    2. prepare: train or load the weights the cells still to drive need (evaluator.prepare, once, in the
       driver)
    3. cost phase: every (reducer, budget) not yet measured, here, one process, --cost-threads threads,
       before any worker exists -- so no timing is ever taken while parallel workers compete for the cores
    4. closed-loop phase: every cell without an "ok" record, on the chosen executor; each finished cell is
       appended (fsync) to cells.jsonl the moment it arrives, so a kill loses at most the cells in flight
    5. results.csv / results.jsonl rewritten atomically, then the kept-token picture, report.md and plots
"""

from __future__ import annotations

import subprocess
import sys
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .evaluate import load_evaluator, measure_cell_cost
from .grid import Cell, RunConfig, cost_id
from .results import SCHEMA_VERSION, latest_by_key, make_row, write_results
from .rundir import RunDir, create_run_dir


@dataclass(frozen=True)
class Execution:
    """How a run is executed; not part of its identity (local and Ray give the same numbers)."""

    executor: str = "local"  # local | ray
    workers: int | None = None  # local: processes (0 = in the driver); ray: actors (None = cluster CPUs)
    address: str | None = None
    max_attempts: int = 3
    cpus_per_worker: float = 1.0
    gpus_per_worker: float | None = None
    progress: bool = True
    plots: bool = True


def training_workers(execution: Execution) -> int:
    """Processes for what `prepare` trains, on this machine: the local executor's worker count (the
    cores the run was given); 1 under Ray, whose actors may live on other machines."""
    if execution.executor == "local" and execution.workers:
        return int(execution.workers)
    return 1


def git_info() -> dict[str, Any]:
    """Commit and dirtiness of the checkout tokenbench is imported from ('unknown' outside git)."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True, timeout=10, check=True).stdout
        return {"git_commit": commit, "git_dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": "unknown", "git_dirty": False}


def _progress(total: int, initial: int, desc: str, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="cell", disable=not enabled, file=sys.stderr,
                dynamic_ncols=True)


def derive_rows(config: RunConfig, run_dir: RunDir, visual_tokens: dict[tuple[str, int], int]
                ) -> list[dict[str, Any]]:
    """One SCHEMA row per finished cell, in grid order: its latest record joined with its cost record."""
    cells = latest_by_key(run_dir.cells_log.read(), "cell_id")
    costs = latest_by_key(run_dir.cost_log.read(), "cost_id")
    static = {"profile": config.profile, "protocol": config.protocol, "seed": config.seed,
              "device": config.device, "config_hash": config.config_hash(), "schema_version": SCHEMA_VERSION}
    rows = []
    for cell in config.cells():
        rec = cells.get(cell.cell_id)
        if rec is None:
            continue
        values = {k: v for k, v in rec.items() if k not in ("route_results", "traceback")}
        values.update(static)
        values["visual_tokens"] = visual_tokens.get((cell.reducer, cell.budget))
        values["replicate"] = cell.replicate  # records written before replicates existed lack it
        cost = costs.get(cost_id(cell.reducer, cell.budget))
        if cost is None:
            values["cost_status"] = "missing"
        else:
            skip = ("cost_id", "reducer", "budget", "traceback")
            values.update({k: v for k, v in cost.items() if k not in skip})
        rows.append(make_row(values))
    return rows


def pending_cells(config: RunConfig, run_dir: RunDir) -> list[Cell]:
    """The grid's cells without an "ok" record, in grid order."""
    done = {cid for cid, rec in latest_by_key(run_dir.cells_log.read(), "cell_id").items()
            if rec.get("status") == "ok"}
    return [c for c in config.cells() if c.cell_id not in done]


def execute(config: RunConfig, out: Path, execution: Execution,
            visual_tokens: dict[tuple[str, int], int], grow: bool = False) -> int:
    """Run (or resume, or with `grow` extend) the grid into `out`. Returns 0 if every cell, cost and the
    report succeeded, else 1."""
    run_dir = create_run_dir(out, config, asdict(execution), grow=grow)
    say = print if execution.progress else (lambda *a, **k: None)
    say(f"tokenbench run: {len(config.cells())} cells -> {run_dir.root} (config {config.config_hash()})",
        file=sys.stderr)

    cells = pending_cells(config, run_dir)
    driver_evaluator = load_evaluator(config)
    try:
        runtime = driver_evaluator.prepare(progress=execution.progress, workers=training_workers(execution),
                                           cells=cells) or {}
    except (Exception, SystemExit) as err:  # SystemExit: a nested CLI call (training's data collector)
        traceback.print_exc()
        print(f"tokenbench run: preparing the weights failed ({type(err).__name__}: {err}); no cell was "
              "driven. Fix the cause and rerun the same command.", file=sys.stderr)
        return 1
    provenance = {**git_info(), "weights_hash": runtime.get("weights_hash", "")}

    # --- cost phase: uncontended, in this process, before any worker starts
    measured = latest_by_key(run_dir.cost_log.read(), "cost_id")
    todo = [k for k in config.cost_keys() if measured.get(cost_id(*k), {}).get("cost_status") != "ok"]
    bar = _progress(len(config.cost_keys()), len(config.cost_keys()) - len(todo), "cost", execution.progress)
    for reducer, budget in todo:
        record = measure_cell_cost(driver_evaluator, reducer, budget)
        record["cost_id"] = cost_id(reducer, budget)
        run_dir.cost_log.append(record)
        bar.update(1)
    bar.close()
    del driver_evaluator  # the workers load their own copies

    # --- closed-loop phase
    bar = _progress(len(config.cells()), len(config.cells()) - len(cells), "cells", execution.progress)

    def on_record(record: dict[str, Any]) -> None:
        record.update(provenance)
        run_dir.cells_log.append(record)  # fsync'd: from here on the cell is never recomputed or lost
        bar.update(1)
        if record.get("status") != "ok":
            bar.write(f"tokenbench run: cell {record['cell_id']} failed: {record.get('error')}")

    try:
        if execution.executor == "ray":
            from .executor_ray import run_ray

            run_ray(cells, config, runtime, on_record, address=execution.address, workers=execution.workers,
                    cpus_per_worker=execution.cpus_per_worker, gpus_per_worker=execution.gpus_per_worker,
                    max_attempts=execution.max_attempts)
        else:
            from .executor_local import run_local

            run_local(cells, config, runtime, on_record, workers=execution.workers or 0,
                      max_attempts=execution.max_attempts)
    finally:
        bar.close()
        write_results(run_dir.root, derive_rows(config, run_dir, visual_tokens))

    # --- pictures and the report (from results.csv); a failure here loses no result
    if execution.plots:
        from .plots import write_kept_tokens

        write_kept_tokens(run_dir, config, runtime)
    from .report import write_report

    report_ok = True
    try:
        write_report(run_dir.root, plots=execution.plots)
    except Exception:  # the results are safe in results.csv; the report can be rebuilt from it
        traceback.print_exc()
        print(f"tokenbench run: writing the report failed; the results are in {run_dir.results_csv} and "
              f"`tokenbench report {run_dir.root}` rebuilds it", file=sys.stderr)
        report_ok = False
    rows = derive_rows(config, run_dir, visual_tokens)
    failed = [r["cell_id"] for r in rows if r["status"] != "ok"]
    cost_failed = sorted({f"{r['reducer']}@{r['budget']}" for r in rows if r["cost_status"] != "ok"})
    say(f"tokenbench run: {len(rows) - len(failed)}/{len(config.cells())} cells ok; results in "
        f"{run_dir.results_csv}, report in {run_dir.report_path}", file=sys.stderr)
    if failed:
        say(f"tokenbench run: {len(failed)} failed cell(s): {', '.join(failed)} (rerun the same command to "
            "retry them)", file=sys.stderr)
    if cost_failed:
        say(f"tokenbench run: cost not measured for {', '.join(cost_failed)} (see cost.jsonl)",
            file=sys.stderr)
    return 1 if failed or cost_failed or not report_ok else 0
