"""The statistics and markdown every report table is built from (tokenbench.run.report and its
replicate tables): a results frame's rows for a reducer, their mean ± sample std, and formatting.

A cell's DS/RC/IS are already means over its routes; these helpers take mean ± sample std over the
cells' runs, and count only cells with status "ok".
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from .results import read_results_csv


def load_frame(csv_path: Path) -> pd.DataFrame:
    return pd.DataFrame(read_results_csv(csv_path))


def total_tokens(df: pd.DataFrame) -> int:
    return int(df["visual_tokens"].max())


def reducer_rows(df: pd.DataFrame, reducer: str, budget: int) -> pd.DataFrame:
    """Rows of `reducer` at `budget`; a keep-every-token reference (one budget, = its T*N visual tokens)
    stands in at every budget."""
    rows = df[df["reducer"] == reducer]
    at_budget = rows[rows["budget"] == budget]
    if len(at_budget) or rows.empty:
        return at_budget
    budgets = set(rows["budget"])
    if len(budgets) == 1 and int(next(iter(budgets))) == total_tokens(df):
        return rows
    return at_budget


def ok(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"] == "ok"]


def stat(values: Iterable[float]) -> tuple[float, float, int]:
    """(mean, sample std, n); std is nan for n < 2."""
    vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    n = len(vals)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(vals) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else math.nan
    return mean, std, n


def fmt(mean: float, std: float = math.nan, digits: int = 1) -> str:
    if math.isnan(mean):
        return "–"
    if math.isnan(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def fmt_num(value: Any, sig: int = 4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    value = float(value)
    if value == 0:
        return "0"
    return f"{value:.{sig}g}"


def driving(rows: pd.DataFrame) -> dict[str, tuple[float, float, int]]:
    """DS, RC, IS as mean ± std over runs (each run's value is already a mean over routes)."""
    rows = ok(rows)
    return {"ds": stat(rows["ds"]), "rc": stat(rows["rc"]), "is": stat(rows["is"])}


def first(rows: pd.DataFrame, column: str) -> Any:
    vals = [v for v in rows[column] if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return vals[0] if vals else None


def table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"
