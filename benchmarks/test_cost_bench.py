"""All-token vs 120-token end-to-end speed-up of one step, as a paired ratio with its spread (1 thread).

    .venv/bin/pytest benchmarks/test_cost_bench.py -s        # prints the ratios; JSON: --benchmark-json=PATH

One step = `tokenbench.cost.pipeline.step_callable(model)` on the driving MLLM
(`tokenbench.model.build_mllm`, profile `default`: T=10 frames of N=100 tokens, so 1,000 visual tokens
all-token vs 120 reduced); when tokenbench.model cannot be imported, on the reference composition
`tokenbench.cost.reference.ReferenceStep` instead (recorded as `pipeline` in extra_info).
The ratio = median(all-token step) / median(reduced step), both timed interleaved in this process
(`paired_timing`: 3 warm-ups, 5 repeats of 10 pairs), reported as the median over repeats with
[min, max]. Absolute times on this shared VM drift; the ratio is the number to quote. Nothing here is
asserted about speed (benchmarks are not tests); the same numbers come from
`tokenbench cost --reducers all,storm,random --budget 120 --paired --repeats 5`.
"""

from __future__ import annotations

import pytest
import torch

PROFILE = "default"
BUDGET = 120
REDUCED = ("storm", "random")  # the paper's method (with its predictor) and the cheapest selection


def _build(reducer: str, budget: int | None):
    try:
        from tokenbench.model import build_mllm
    except ImportError:
        from tokenbench.cost.reference import ReferenceStep
        from tokenbench.profiles import get_profile

        return "reference", ReferenceStep(get_profile(PROFILE), reducer, budget)
    return "model", build_mllm(PROFILE, reducer=reducer, budget=budget).eval()


@pytest.fixture(scope="module")
def models():
    torch.set_num_threads(1)
    built = {"all": _build("all", None)}
    for rid in REDUCED:
        built[rid] = _build(rid, BUDGET)
    return built


@pytest.mark.parametrize("reducer", ["all", *REDUCED])
def test_step_latency(models, reducer, benchmark):
    from tokenbench.cost.pipeline import provenance, step_callable

    pipeline, model = models[reducer]
    step = step_callable(model)
    benchmark.extra_info.update(pipeline=pipeline, reducer=reducer, **provenance(model))
    benchmark.pedantic(step, rounds=10, warmup_rounds=3, iterations=1)


@pytest.mark.parametrize("reducer", REDUCED)
def test_paired_speedup(models, reducer, benchmark):
    from tokenbench.cost.pipeline import count_step, provenance, step_callable
    from tokenbench.cost.timing import paired_timing

    pipeline, full = models["all"]
    _, reduced = models[reducer]
    paired = paired_timing(step_callable(full), step_callable(reduced), warmup=3, iters=10, repeats=5)
    macs_ratio = count_step(full).total / count_step(reduced).total
    info = {"pipeline": pipeline, "reducer": reducer, "budget": BUDGET, "speedup": paired.ratio,
            "speedup_min": paired.spread[0], "speedup_max": paired.spread[1], "ratios": list(paired.ratios),
            "all_ms": [1e3 * s.median for s in paired.a], "reduced_ms": [1e3 * s.median for s in paired.b],
            "macs_ratio": macs_ratio, **provenance(full)}
    benchmark.extra_info.update(info)
    benchmark.pedantic(step_callable(reduced), rounds=1, iterations=1)  # keeps the benchmark table complete
    print(f"\n{pipeline} {PROFILE}: all-token / {reducer}@{BUDGET} end-to-end speed-up {paired.ratio:.2f}x "
          f"[{paired.spread[0]:.2f}-{paired.spread[1]:.2f}] over {len(paired.ratios)} repeats "
          f"(MACs ratio {macs_ratio:.2f}x; {info['threads']} thread, {info['dtype']}, {info['attention']})")
