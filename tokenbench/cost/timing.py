"""Wall-clock timing of one call, alone or paired with another, following a fixed protocol.

Protocol (/work/shared/docs/cost-measurement.md §5): the caller sets the thread count
(`torch.set_num_threads`, 1 by default on these shared 2-vCPU machines, where 2 threads stall whenever the
other vCPU is busy), eval mode and `torch.inference_mode()`; `warmup` untimed calls pay for allocation
and oneDNN primitive creation; then `iters` calls timed with `time.perf_counter_ns`; report the median
(FPS = 1 / median), min and the inter-quartile range. On CUDA the callable must synchronise itself.

Absolute CPU times drift ~1.5x between runs on a loaded VM; the ratio of two configurations timed
interleaved in one process is stable to a few percent. `paired_timing` does that: each repeat runs the
two callables alternately (A B, B A, A B, ... so neither always runs second), takes each one's median and
their ratio; the spread of that ratio over repeats is the number's uncertainty.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

Clock = Callable[[], int]  # nanoseconds


@dataclass(frozen=True)
class TimingStats:
    """Summary of timed samples (seconds)."""

    samples: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.samples:
            raise ValueError("TimingStats needs at least one sample")

    @property
    def median(self) -> float:
        return statistics.median(self.samples)

    @property
    def minimum(self) -> float:
        return min(self.samples)

    @property
    def iqr(self) -> tuple[float, float]:
        if len(self.samples) < 2:
            return (self.samples[0], self.samples[0])
        q = statistics.quantiles(self.samples, n=4, method="inclusive")
        return (q[0], q[2])

    @property
    def fps(self) -> float:
        return 1.0 / self.median if self.median > 0 else float("inf")

    def to_dict(self) -> dict[str, object]:
        return {"median_s": self.median, "min_s": self.minimum, "iqr_s": list(self.iqr), "fps": self.fps,
                "n": len(self.samples), "samples_s": list(self.samples)}


def _check_counts(warmup: int, iters: int, repeats: int = 1) -> None:
    for name, value, low in (("warmup", warmup, 0), ("iters", iters, 1), ("repeats", repeats, 1)):
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def _timed(fn: Callable[[], object], clock: Clock) -> float:
    start = clock()
    fn()
    return (clock() - start) / 1e9


def time_call(fn: Callable[[], object], *, warmup: int = 3, iters: int = 10,
              clock: Clock = time.perf_counter_ns) -> TimingStats:
    """Time `fn()` `iters` times after `warmup` untimed calls."""
    _check_counts(warmup, iters)
    for _ in range(warmup):
        fn()
    return TimingStats(tuple(_timed(fn, clock) for _ in range(iters)))


@dataclass(frozen=True)
class PairedTiming:
    """Two configurations timed interleaved: per-repeat stats and the ratio median(A) / median(B)."""

    a: tuple[TimingStats, ...]  # one entry per repeat
    b: tuple[TimingStats, ...]

    @property
    def ratios(self) -> tuple[float, ...]:
        return tuple(sa.median / sb.median for sa, sb in zip(self.a, self.b))

    @property
    def ratio(self) -> float:
        """Median over repeats of median(A) / median(B): "B is this many times faster than A"."""
        return statistics.median(self.ratios)

    @property
    def spread(self) -> tuple[float, float]:
        return (min(self.ratios), max(self.ratios))

    def to_dict(self) -> dict[str, object]:
        return {"ratio": self.ratio, "ratio_min": self.spread[0], "ratio_max": self.spread[1],
                "ratios": list(self.ratios), "a": [s.to_dict() for s in self.a],
                "b": [s.to_dict() for s in self.b]}


def paired_timing(fn_a: Callable[[], object], fn_b: Callable[[], object], *, warmup: int = 3,
                  iters: int = 10, repeats: int = 3, clock: Clock = time.perf_counter_ns) -> PairedTiming:
    """Time A and B alternately in one process; `repeats` independent ratios of their medians."""
    _check_counts(warmup, iters, repeats)
    for _ in range(warmup):
        fn_a()
        fn_b()
    per_a: list[TimingStats] = []
    per_b: list[TimingStats] = []
    for _ in range(repeats):
        samples_a: list[float] = []
        samples_b: list[float] = []
        for i in range(iters):
            if i % 2 == 0:
                samples_a.append(_timed(fn_a, clock))
                samples_b.append(_timed(fn_b, clock))
            else:
                samples_b.append(_timed(fn_b, clock))
                samples_a.append(_timed(fn_a, clock))
        per_a.append(TimingStats(tuple(samples_a)))
        per_b.append(TimingStats(tuple(samples_b)))
    return PairedTiming(tuple(per_a), tuple(per_b))
