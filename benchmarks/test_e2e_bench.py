"""Regression gates on the end-to-end policy step: all-token vs 120-token models (default profile, 1 thread).

    .venv/bin/pytest benchmarks/test_e2e_bench.py                       # ratios + absolute timings
    .venv/bin/pytest benchmarks/test_e2e_bench.py --benchmark-storage=file://benchmarks/baseline \\
        --benchmark-compare=0001 --benchmark-compare-fail=median:50%    # + compare with the baseline

One step = `tokenbench.cost.pipeline.step_callable(model)`: the new frame through the encoder, the T-frame
window through reducer -> projector -> LLM prefill -> waypoint head, on fixed inputs, eval mode,
torch.inference_mode (the same step `tokenbench run` times for its FPS column).

Two kinds of gate (docs/run.md "Regression gates"):
  * ratio (asserted): all-token median / reduced median, timed interleaved in this process
    (`tokenbench.cost.timing.paired_timing`, 3 repeats of 10 pairs after 3 warm-ups). A ratio measured in
    one run is stable on a shared VM where absolute times are not (docs cost-measurement §5). The test
    fails if a ratio falls below `min_ratio` in benchmarks/baseline/e2e_ratios.json (2/3 of the ratio
    measured when the baseline was written: the reduced step got >= 1.5x slower relative to all-token).
  * absolute (pytest-benchmark): each step's median, compared with the committed baseline run with
    --benchmark-compare-fail=median:50% (a noisy shared VM needs >= 50%; only meaningful on the same
    machine type as the baseline's).
Regenerate the baselines on a quiet machine with benchmarks/baseline/update_e2e.sh.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

PROFILE = "default"
REDUCED = ("storm", "tome")  # the paper's method and a cheap training-free merger, both at 120 tokens
BUDGET = 120
BASELINE = Path(__file__).parent / "baseline" / "e2e_ratios.json"


@pytest.fixture(scope="module")
def steps():
    from tokenbench.cost.pipeline import step_callable
    from tokenbench.model import build_mllm

    torch.set_num_threads(1)
    models = {"all": build_mllm(PROFILE, "all").eval()}
    for rid in REDUCED:
        models[f"{rid}@{BUDGET}"] = build_mllm(PROFILE, rid, BUDGET).eval()
    return {name: step_callable(m) for name, m in models.items()}


@pytest.mark.parametrize("reducer", REDUCED)
def test_e2e_speedup_ratio(steps, reducer, record_property):
    from tokenbench.cost.timing import paired_timing

    name = f"{reducer}@{BUDGET}"
    paired = paired_timing(steps["all"], steps[name], warmup=3, iters=10, repeats=3)
    result = {"ratio": paired.ratio, "spread": list(paired.spread),
              "all_ms": 1e3 * paired.a[-1].median, "reduced_ms": 1e3 * paired.b[-1].median}
    for key, value in result.items():
        record_property(key, value)
    print(f"\n{name}: all-token / reduced = {paired.ratio:.3f} (spread {paired.spread[0]:.3f}-"
          f"{paired.spread[1]:.3f}; all {result['all_ms']:.1f} ms, reduced {result['reduced_ms']:.1f} ms)")
    if os.environ.get("TOKENBENCH_WRITE_BASELINE"):
        data = json.loads(BASELINE.read_text()) if BASELINE.exists() else {}
        data[name] = {"ratio": round(paired.ratio, 4), "min_ratio": round(paired.ratio * 2 / 3, 4),
                      "spread": [round(x, 4) for x in paired.spread], "profile": PROFILE, "threads": 1}
        BASELINE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        return
    gate = json.loads(BASELINE.read_text())[name]
    assert paired.ratio >= gate["min_ratio"], (
        f"{name}: all-token / reduced step time fell to {paired.ratio:.3f} (spread {paired.spread}); the "
        f"baseline measured {gate['ratio']} and the gate is {gate['min_ratio']}")


@pytest.mark.parametrize("name", ["all", *(f"{r}@{BUDGET}" for r in REDUCED)])
def test_e2e_step_latency(steps, name, benchmark):
    benchmark.extra_info.update(profile=PROFILE, threads=torch.get_num_threads())
    benchmark.pedantic(steps[name], rounds=10, warmup_rounds=3, iterations=1)
