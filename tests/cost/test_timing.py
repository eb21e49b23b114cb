"""The timers' bookkeeping (warm-up, counts, interleaving, medians, ratios) on a fake clock; no wall time."""

from __future__ import annotations

import pytest

from tokenbench.cost.timing import TimingStats, paired_timing, time_call


class FakeClock:
    """Nanosecond clock that only advances when a fake workload "runs"."""

    def __init__(self) -> None:
        self.now = 0
        self.log: list[str] = []

    def __call__(self) -> int:
        return self.now

    def workload(self, name: str, durations_ns: list[int]):
        it = iter(durations_ns)

        def run() -> None:
            self.log.append(name)
            self.now += next(it)

        return run


def test_time_call_skips_warmup_and_takes_the_median() -> None:
    clock = FakeClock()
    fn = clock.workload("a", [999_000_000] * 2 + [3, 1, 2, 50, 4])  # two slow warm-ups, then 5 timed calls
    stats = time_call(fn, warmup=2, iters=5, clock=clock)
    assert stats.samples == (3e-9, 1e-9, 2e-9, 50e-9, 4e-9)
    assert stats.median == 3e-9 and stats.minimum == 1e-9
    assert stats.fps == pytest.approx(1 / 3e-9)
    assert stats.iqr == (2e-9, 4e-9)


def test_paired_timing_interleaves_and_reports_ratios() -> None:
    clock = FakeClock()
    warm, iters, repeats = 1, 4, 3
    # A takes 10 ns every time; B takes 2 ns in repeat 0, 5 ns in repeat 1, 4 ns in repeat 2
    a = clock.workload("A", [10] * (warm + iters * repeats))
    b = clock.workload("B", [1] * warm + [2] * iters + [5] * iters + [4] * iters)
    paired = paired_timing(a, b, warmup=warm, iters=iters, repeats=repeats, clock=clock)
    assert clock.log[:2] == ["A", "B"]  # warm-up
    assert clock.log[2:10] == ["A", "B", "B", "A", "A", "B", "B", "A"]  # alternating order within a repeat
    assert len(paired.a) == len(paired.b) == repeats
    assert all(len(s.samples) == iters for s in paired.a + paired.b)
    assert paired.ratios == (5.0, 2.0, 2.5)
    assert paired.ratio == 2.5 and paired.spread == (2.0, 5.0)
    d = paired.to_dict()
    assert d["ratio"] == 2.5 and d["ratios"] == [5.0, 2.0, 2.5]


def test_bad_counts_are_named() -> None:
    with pytest.raises(ValueError, match="iters"):
        time_call(lambda: None, iters=0)
    with pytest.raises(ValueError, match="warmup"):
        time_call(lambda: None, warmup=-1)
    with pytest.raises(ValueError, match="repeats"):
        paired_timing(lambda: None, lambda: None, repeats=0)
    with pytest.raises(ValueError, match="at least one sample"):
        TimingStats(())
