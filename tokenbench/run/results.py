"""The results schema and the run directory: append-only logs, atomic derived files, resume.

A run directory holds

    config.json     what the run is (RunConfig identity + its hash), written once, atomically
    cells.jsonl     append-only log, one JSON line per finished closed-loop cell (fsync'd): the truth
    cost.jsonl      append-only log, one JSON line per measured (reducer, budget) cost
    results.csv     derived: one row per cell, columns = SCHEMA (rewritten via temp file + os.replace)
    results.jsonl   derived: the same rows as JSON lines
    report.md, plots/*.png   derived from results.csv by `tokenbench report DIR`

A process killed in the middle of an append leaves at most one torn last line; it is dropped on the next
open (the cell is simply evaluated again). A cell whose latest record has status "ok" is never recomputed;
a "failed" one is retried by the next run with the same arguments.

`SCHEMA` is the stable, documented list of columns (name, type, unit, description); docs/run.md renders it
and a test checks results.csv against it. Columns are only ever added, never renamed or re-typed; a file
written before a column was added (`ADDED_COLUMNS`) reads with that column's default.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tokenbench.atomic import atomic_write_text

RUN_FORMAT = "tokenbench-run"
RUN_FORMAT_VERSION = 1
SCHEMA_VERSION = 2  # 2: the `replicate` column


@dataclass(frozen=True)
class Column:
    name: str
    type: str  # "str" | "int" | "float" | "bool"
    unit: str  # "" when dimensionless
    description: str


# Infraction types with a per-km column of their own (tokenbench.metrics.rules.INFRACTIONS; a type added
# there later lands in other_infractions_per_km until it gets a column).
INFRACTION_TYPES: tuple[str, ...] = (
    "collision_vehicle", "collision_static", "off_road", "wrong_way", "outside_route_lanes", "blocked",
    "route_deviation", "timeout",
)

_C = Column
SCHEMA: tuple[Column, ...] = (
    # --- what the cell is
    _C("cell_id", "str", "", "reducer@budget/track/runR (+ /replicateS for S > 0), unique per row"),
    _C("reducer", "str", "", "reducer id (reducers.available())"),
    _C("budget", "int", "tokens", "token budget asked of the reducer (T*N for the all-token reference)"),
    _C("visual_tokens", "int", "tokens", "visual tokens the LLM actually receives (reducer.output_count)"),
    _C("track", "str", "", "tokenbench.sim track (tiny/short/long: LangAuto-Tiny/-Short/-Long stand-ins)"),
    _C("run", "int", "", "run index r = 0..runs-1"),
    _C("traffic_seed", "int", "", "traffic seed of this run: seed + r"),
    _C("replicate", "int", "",
       "training replicate S of the weights: 0 = the recipe's own training; S > 0 = its last DAgger round "
       "and stage 3 refitted with seed + S (docs/model.md 'Training replicates')"),
    _C("routes", "int", "", "routes driven in this cell"),
    # --- closed-loop driving (means over the cell's routes, CARLA leaderboard style)
    _C("ds", "float", "%", "driving score: mean over routes of RC x IS"),
    _C("rc", "float", "%", "route completion: mean over routes"),
    _C("is", "float", "", "infraction score in [0, 1]: mean over routes"),
    _C("routes_completed", "int", "", "routes that ended with the route completed"),
    _C("terminations", "str", "", "JSON object: routes ended per reason (route_completed, collision, ...)"),
    _C("km_driven", "float", "km", "distance driven over all routes of the cell"),
    _C("steps", "int", "", "policy steps over all routes of the cell"),
    *(
        _C(f"{name}_per_km", "float", "1/km",
           f"{name.replace('_', ' ')} events per km driven (total count / km driven, floor 0.001 km)")
        for name in INFRACTION_TYPES
    ),
    _C("other_infractions_per_km", "str", "1/km",
       "JSON object of per-km rates of infraction types without a column of their own ({} if none)"),
    # --- cost of one policy step, measured once per (reducer, budget) in a separate, uncontended phase
    _C("tflops", "float", "TFLOPs",
       "our whole policy step (encoder, reducer, projector, LLM prefill, head; fvcore convention: "
       "1 multiply-accumulate = 1 FLOP, as the paper counts)"),
    _C("llm_tflops", "float", "TFLOPs", "our LLM prefill alone, same convention"),
    _C("tflops_llava7b", "float", "TFLOPs",
       "LLM prefill projected to LLaVA-1.5-7B (Llama-2-7B) at these visual tokens + the paper's text"),
    _C("tflops_tinyllava", "float", "TFLOPs",
       "LLM prefill projected to TinyLLaVA-1.5B (TinyLlama-1.1B), same tokens (empty past its context)"),
    _C("reducer_gflops", "float", "GFLOPs", "the reducer alone (its declared macs(T, N, D) / 1e9)"),
    _C("peak_memory_gb", "float", "GB",
       "peak memory of one step, weights included (CPU: torch.profiler tensor peak; CUDA: max allocated)"),
    _C("fps", "float", "1/s", "policy steps per second: 1 / median step latency"),
    _C("latency_ms", "float", "ms", "median latency of one policy step"),
    _C("cost_status", "str", "", "ok | failed | missing (cost not measured yet)"),
    _C("cost_error", "str", "", "error message when cost_status is failed"),
    # --- status
    _C("status", "str", "", "ok | failed (closed-loop cell)"),
    _C("error", "str", "", "error message when status is failed (last line of the traceback)"),
    _C("attempts", "int", "", "attempts used (a worker killed mid-cell is retried, up to --max-attempts)"),
    _C("wall_s", "float", "s", "wall-clock time of the cell on its worker"),
    # --- provenance
    _C("profile", "str", "", "tokenbench.profiles profile (smoke/default/paper)"),
    _C("protocol", "str", "",
       "finetune (reducer trained in the loop) | plug (plugged into the all-token model)"),
    _C("seed", "int", "", "base seed of the run (--seed)"),
    _C("device", "str", "", "device of the closed-loop and cost measurements (cpu/cuda)"),
    _C("dtype", "str", "", "dtype of the cost measurement"),
    _C("threads", "int", "", "torch threads of the cost measurement (closed-loop workers use 1 each)"),
    _C("attn_backend", "str", "", "LLM attention implementation of the cost measurement (sdpa/eager/...)"),
    _C("cost_device_name", "str", "", "the device that measured the cost (CPU model or GPU name)"),
    _C("host", "str", "", "host name of the worker that drove the cell"),
    _C("cpu", "str", "",
       "the worker's CPU model and widest vector extension, e.g. 'AMD EPYC (avx2)': closed loops reproduce "
       "exactly on one CPU, not across ('' in files written before this column)"),
    _C("git_commit", "str", "", "git commit of the driver's checkout ('unknown' outside a git checkout)"),
    _C("git_dirty", "bool", "", "true if the checkout had uncommitted changes"),
    _C("tokenbench_version", "str", "", "tokenbench package version"),
    _C("torch_version", "str", "", "torch version on the worker"),
    _C("transformers_version", "str", "", "transformers version on the worker"),
    _C("highway_env_version", "str", "", "highway-env version on the worker"),
    _C("python_version", "str", "", "Python version on the worker"),
    _C("weights_hash", "str", "", "sha256 prefix over the weights directory the run loaded ('' if none)"),
    _C("config_hash", "str", "", "hash of the run configuration (DIR/config.json)"),
    _C("schema_version", "int", "", "version of this schema"),
)
COLUMNS: tuple[str, ...] = tuple(c.name for c in SCHEMA)
# Columns added after schema version 1, with the value a file written before them reads with.
ADDED_COLUMNS: dict[str, Any] = {"replicate": 0, "cpu": ""}
COLUMN_TYPES: dict[str, str] = {c.name: c.type for c in SCHEMA}
# Columns that describe how expensive a step is rather than how well it drives (they differ run to run).
COST_COLUMNS: tuple[str, ...] = (
    "tflops", "llm_tflops", "tflops_llava7b", "tflops_tinyllava", "reducer_gflops", "peak_memory_gb", "fps",
    "latency_ms", "cost_status", "cost_error", "dtype", "threads", "attn_backend", "cost_device_name",
)
# Columns that legitimately differ between two runs of the same grid (timing, where, when, which commit).
NONDETERMINISTIC_COLUMNS: tuple[str, ...] = COST_COLUMNS + (
    "wall_s", "host", "cpu", "git_commit", "git_dirty", "attempts",
)


class SchemaError(ValueError):
    """A results file does not match SCHEMA; the message names the file and the problem."""


# --------------------------------------------------------------------------------------- atomic files
class JsonlLog:
    """An append-only JSON-lines log; every append is flushed and fsync'd before it returns."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def read(self) -> list[dict[str, Any]]:
        """Every complete record. A torn last line (a kill mid-append) is ignored; a bad line elsewhere is
        corruption and raises SchemaError naming the line."""
        if not self.path.exists():
            return []
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        torn_tail = not text.endswith("\n")
        records = []
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as err:
                if torn_tail and number == len(lines):
                    break
                raise SchemaError(f"{self.path}:{number}: not a JSON record ({err})") from err
        return records

    def repair(self) -> None:
        """Cut a torn last line so that the next append starts on a fresh line."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)
                fh.flush()
                os.fsync(fh.fileno())

    def append(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, sort_keys=True, default=_json_default) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())


def _json_default(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy / torch scalars
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def latest_by_key(records: Iterable[dict[str, Any]], key: str) -> dict[str, dict[str, Any]]:
    """The last record for each value of `key` (a retried cell's newer record replaces the older one)."""
    out: dict[str, dict[str, Any]] = {}
    for rec in records:
        out[rec[key]] = rec
    return out


# --------------------------------------------------------------------------------------- rows
def coerce(value: Any, type_name: str) -> Any:
    """A value in its schema type, or None for missing; raises ValueError on a value of the wrong type."""
    if value is None or (isinstance(value, str) and value == "" and type_name != "str"):
        return None
    if type_name == "str":
        return str(value)
    if type_name == "bool":
        if isinstance(value, bool):
            return value
        if str(value).lower() in ("true", "1"):
            return True
        if str(value).lower() in ("false", "0"):
            return False
        raise ValueError(f"{value!r} is not a bool")
    if type_name == "int":
        if isinstance(value, bool):
            raise ValueError(f"{value!r} is a bool, not an int")
        as_float = float(value)
        if not as_float.is_integer():
            raise ValueError(f"{value!r} is not an integer")
        return int(as_float)
    if type_name == "float":
        out = float(value)
        return None if math.isnan(out) else out
    raise ValueError(f"unknown schema type {type_name!r}")


def make_row(values: dict[str, Any]) -> dict[str, Any]:
    """A full row in SCHEMA order: unknown keys are an error (a typo would otherwise vanish silently)."""
    unknown = sorted(set(values) - set(COLUMNS))
    if unknown:
        raise SchemaError(f"values for columns not in SCHEMA: {unknown}")
    row = {}
    for col in SCHEMA:
        try:
            row[col.name] = coerce(values.get(col.name), col.type)
        except (TypeError, ValueError) as err:
            raise SchemaError(f"column {col.name!r} ({col.type}): {err}") from None
    row["schema_version"] = SCHEMA_VERSION
    return row


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def rows_to_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_csv_cell(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def write_results(directory: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite results.csv and results.jsonl atomically (each is either the old or the new version)."""
    directory = Path(directory)
    atomic_write_text(directory / "results.csv", rows_to_csv(rows))
    lines = "".join(json.dumps({c: row.get(c) for c in COLUMNS}) + "\n" for row in rows)
    atomic_write_text(directory / "results.jsonl", lines)


def read_results_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a results.csv, typed per SCHEMA. Raises SchemaError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"{path}: no such file (a run directory holds results.csv once a cell finished)")
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise SchemaError(f"{path}: empty file (expected a header row)") from None
        check_header(header, str(path))
        absent = {name: value for name, value in ADDED_COLUMNS.items() if name not in header}
        rows = []
        for number, raw in enumerate(reader, start=2):
            if len(raw) != len(header):
                raise SchemaError(f"{path}:{number}: {len(raw)} fields, the header has {len(header)}")
            row = {}
            for name, text in zip(header, raw):
                try:
                    row[name] = coerce(text, COLUMN_TYPES[name])
                except ValueError as err:
                    raise SchemaError(f"{path}:{number}: column {name!r}: {err}") from None
            rows.append({**row, **absent})
    return rows


def check_header(header: list[str], where: str) -> None:
    missing = [c for c in COLUMNS if c not in header and c not in ADDED_COLUMNS]
    extra = [c for c in header if c not in COLUMNS]
    if missing or extra:
        raise SchemaError(
            f"{where}: columns do not match the results schema v{SCHEMA_VERSION}"
            + (f"; missing {missing}" if missing else "") + (f"; unknown {extra}" if extra else "")
        )
    if len(set(header)) != len(header):
        raise SchemaError(f"{where}: duplicate column names in the header")


def schema_markdown() -> str:
    """SCHEMA as a markdown table (rendered into docs/run.md)."""
    lines = ["| column | type | unit | description |", "|---|---|---|---|"]
    for col in SCHEMA:
        lines.append(f"| `{col.name}` | {col.type} | {col.unit} | {col.description} |")
    return "\n".join(lines) + "\n"
