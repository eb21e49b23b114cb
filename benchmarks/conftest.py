"""Benchmark set-up: one CPU thread (timings on a shared 2-core VM are only comparable that way), and a
summary table of every reducer benchmark at the end of the run (median ms, MACs, target, met?)."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# Filled through the `reducer_results` fixture: one dict per reducer benchmarked in this run.
REDUCER_RESULTS: list[dict[str, object]] = []


@pytest.fixture(scope="session")
def reducer_results() -> list[dict[str, object]]:
    """Where test_reducers_bench.py leaves its medians for the summary table."""
    return REDUCER_RESULTS


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not REDUCER_RESULTS:
        return
    write = terminalreporter.write_line
    write("")
    write("reducers at B=1, T=30, N=100, D=256 -> 120 (1 thread, eval, inference_mode)")
    write(f"| {'reducer':28} | {'median ms':>9} | {'min ms':>7} | {'MACs':>15} | {'target ms':>9} | met |")
    write(f"|{'-' * 30}|{'-' * 10}:|{'-' * 8}:|{'-' * 16}:|{'-' * 10}:|-----|")
    for row in sorted(REDUCER_RESULTS, key=lambda r: str(r["reducer"])):
        target = row["target_ms"]
        met = "–" if target is None else ("yes" if row["median_ms"] <= target else "no")
        target_text = "–" if target is None else f"{target:g}"
        write(f"| {row['reducer']:28} | {row['median_ms']:9.2f} | {row['min_ms']:7.2f} | {row['macs']:15,} | "
              f"{target_text:>9} | {met:3} |")
