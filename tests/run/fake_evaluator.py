"""TEST DOUBLE for `tokenbench run` — not a simulator, not a model, and its numbers are not results.

Injected with TOKENBENCH_TEST_EVALUATOR="tests/run/fake_evaluator.py:FakeEvaluator". It returns
deterministic pseudo-random route results (a function of the cell and its traffic seed only), so the
harness (grid, executors, resume, schema, report) can be tested in seconds. The spec is stored in the
run's configuration, so a directory of fake results can never be resumed by a real run.

Knobs (environment variables, forwarded to Ray actors by the executor):
    TOKENBENCH_FAKE_SLEEP       seconds each cell sleeps (to kill a run in the middle)
    TOKENBENCH_FAKE_LOG         file to which each evaluated cell id is appended (detects recomputation)
    TOKENBENCH_FAKE_CRASH_DIR   with TOKENBENCH_FAKE_CRASH_CELLS (comma list of cell ids): the first attempt
                                at such a cell os._exit()s its worker (a marker file in the dir remembers it)
    TOKENBENCH_FAKE_FAIL        comma list of cell ids whose evaluation raises RuntimeError
    TOKENBENCH_FAKE_PREPARE_FAIL  if set, `prepare` (training) raises RuntimeError
    TOKENBENCH_FAKE_PREPARE_LOG   file to which `prepare` appends one line: the ids of the cells it was given
    TOKENBENCH_FAKE_PIDS        directory where each cell writes "<pid>" of its worker before it sleeps
    TOKENBENCH_FAKE_HANG_AFTER  N: once N cells are in TOKENBENCH_FAKE_LOG, every further cell sleeps 300 s
"""

from __future__ import annotations

import hashlib
import os
import random
import time
from pathlib import Path
from typing import Any

ROUTES_PER_TRACK = 16


def _rng(*parts: Any) -> random.Random:
    return random.Random(hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest())


class FakeEvaluator:
    def __init__(self, config: Any, runtime: dict[str, Any] | None = None) -> None:
        self.config = config
        self.runtime = runtime or {}

    @staticmethod
    def check(config: Any) -> None:
        if config.routes_per_track is not None and config.routes_per_track > ROUTES_PER_TRACK:
            raise ValueError(f"--routes-per-track {config.routes_per_track} exceeds the {ROUTES_PER_TRACK} "
                             "routes of the fake tracks")

    def prepare(self, progress: bool = True, workers: int = 1, cells: list[Any] | None = None
                ) -> dict[str, Any]:
        if os.environ.get("TOKENBENCH_FAKE_PREPARE_FAIL"):
            raise RuntimeError("fake training failure")
        if os.environ.get("TOKENBENCH_FAKE_PREPARE_LOG"):  # the cells the driver asked weights for
            with open(os.environ["TOKENBENCH_FAKE_PREPARE_LOG"], "a") as fh:
                fh.write(" ".join(c.cell_id for c in cells or []) + "\n")
        return {"weights": "", "weights_hash": "fake-weights"}

    def drive(self, cell: Any) -> list[dict[str, Any]]:
        cid = cell.cell_id
        logged_before = 0  # cells in the log before this one: decides HANG_AFTER without a race
        if os.environ.get("TOKENBENCH_FAKE_LOG"):
            log_path = Path(os.environ["TOKENBENCH_FAKE_LOG"])
            logged_before = len(log_path.read_text().split()) if log_path.exists() else 0
            with open(log_path, "a") as fh:
                fh.write(cid + "\n")
        crash_dir = os.environ.get("TOKENBENCH_FAKE_CRASH_DIR")
        if crash_dir and cid in os.environ.get("TOKENBENCH_FAKE_CRASH_CELLS", "").split(","):
            marker = Path(crash_dir) / (cid.replace("/", "_") + ".crashed")
            if not marker.exists():
                marker.write_text("crashed once\n")
                os._exit(3)  # a worker dying in the middle of a cell
        if cid in os.environ.get("TOKENBENCH_FAKE_FAIL", "").split(","):
            raise RuntimeError(f"fake failure of {cid}")
        if os.environ.get("TOKENBENCH_FAKE_PIDS"):
            (Path(os.environ["TOKENBENCH_FAKE_PIDS"]) / str(os.getpid())).write_text(cid + "\n")
        sleep = float(os.environ.get("TOKENBENCH_FAKE_SLEEP", "0"))
        hang_after = os.environ.get("TOKENBENCH_FAKE_HANG_AFTER")
        # Counted before this cell's own line was appended: reading the count afterwards let two workers
        # that logged cells N and N+1 at once both see N+1 and both hang, with only N-1 cells finished.
        if hang_after and os.environ.get("TOKENBENCH_FAKE_LOG") and logged_before >= int(hang_after):
            sleep = 300.0
        time.sleep(sleep)
        n = self.config.routes_per_track or ROUTES_PER_TRACK
        quality = _rng(cell.reducer, cell.budget).uniform(0.3, 0.9)
        routes = []
        for i in range(n):
            rng = _rng(cid, cell.traffic_seed, i)
            rc = 100.0 * min(1.0, quality + rng.uniform(-0.2, 0.2))
            collisions = rng.choice([0, 0, 1])
            is_ = 0.6 ** collisions
            length = rng.uniform(100.0, 600.0)
            routes.append({  # tokenbench.metrics.RouteResult.to_dict() fields
                "route_id": f"{cell.track}-{i:02d}", "track": cell.track, "seed": cell.run,
                "traffic_seed": cell.traffic_seed, "ds": rc * is_, "rc": rc, "is_": is_,
                "infractions": {"collision_vehicle": collisions, "off_road": rng.choice([0, 1])},
                "outside_route_lanes_m": 0.0, "km_driven": length * rc / 100.0 / 1000.0,
                "steps": rng.randint(50, 300), "duration_s": rng.uniform(5.0, 30.0),
                "termination": "route_completed" if rc >= 100 else ("collision" if collisions else "timeout"),
                "route_length_m": length, "agent": f"fake:{cell.reducer}@{cell.budget}",
            })
        return routes

    def cost(self, reducer: str, budget: int) -> dict[str, Any]:
        tokens = self.config.total_tokens if self.config.keeps_all.get(reducer) else budget
        return {
            "tflops": 1e-6 * (tokens + 24), "llm_tflops": 8e-7 * (tokens + 24),
            "tflops_llava7b": 6.5e-3 * (tokens + 40),
            "tflops_tinyllava": 9.7e-4 * (tokens + 40), "reducer_gflops": 0.01 * len(reducer),
            "peak_memory_gb": 0.05 + 1e-5 * tokens, "fps": 1000.0 / (1 + 0.01 * tokens),
            "latency_ms": 1 + 0.01 * tokens, "dtype": "float32", "threads": self.config.cost_threads,
            "attn_backend": "fake", "cost_device_name": "fake-device",
        }

    def kept_tokens(self, reducer_ids: list[str], budget: int, track: str) -> dict[str, Any]:
        import numpy as np

        T, N = 2, 100
        bev = np.zeros((3, 64, 64), dtype=np.uint8)
        bev[1, :, 16:48] = 255
        bev[2, :, 31:33] = 255
        bev[0, 28:36, 20:26] = 255
        kept = {rid: sorted(_rng(rid).sample(range(T * N), min(budget, T * N))) for rid in reducer_ids}
        return {"bev": bev, "grid": (10, 10), "T": T, "N": N, "kept": kept, "track": track,
                "route": f"{track}-00", "step": 5}
