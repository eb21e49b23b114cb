"""Latency of every registered reducer at the paper geometry (pytest-benchmark; not in the default run).

    .venv/bin/pytest benchmarks/test_reducers_bench.py

B=1, T=30, N=100, D=256 -> budget 120 (tokenbench profile `paper`), one CPU thread, eval mode,
torch.inference_mode, `benchmark.pedantic` with 3 warm-up rounds and 20 timed rounds (medians are what
to compare; a fresh Context per round is built in `setup`, outside the timing); the SToRM family, which
has no target and takes about a second a call, gets 10 rounds. extra_info records the
reducer's analytic `macs(30, 100, 256)` and its target. Targets (checked in the summary table, not
asserted: a loaded machine must not turn a benchmark into a failing test): training-free reducers
<= 5 ms, qformer and hicom <= 10 ms, the SToRM family is reported without a target.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import reducers
from reducers import Context
from tokenbench.profiles import get_profile

PAPER = get_profile("paper")
T, N, D, BUDGET = PAPER.frames, PAPER.tokens_per_frame, PAPER.dim, PAPER.budget
TEXT_DIM, TEXT_LEN = PAPER.llm.hidden, PAPER.text_tokens
KEY_DIM = 64  # head-mean keys of the shared encoder: D / heads = 256 / 4
ROUNDS, ROUNDS_NO_TARGET, WARMUP = 20, 10, 3


def target_ms(reducer_id: str) -> float | None:
    cls = reducers.get_class(reducer_id)
    if not cls.learned:
        return 5.0
    if reducer_id in ("qformer", "hicom"):
        return 10.0
    return None  # the SToRM family: report only


def paper_inputs(seed: int = 0) -> tuple[torch.Tensor, Context]:
    g = torch.Generator().manual_seed(seed)
    attn = torch.rand(1, T * N, generator=g)
    text_mask = torch.ones(1, TEXT_LEN, dtype=torch.bool)
    text_mask[:, TEXT_LEN // 2 :] = False  # a padded instruction, as in the harness
    ctx = Context(
        T=T, N=N,
        text_embeds=torch.randn(1, TEXT_LEN, TEXT_DIM, generator=g), text_mask=text_mask,
        attn_received=attn / attn.sum(), keys=torch.randn(1, T * N, KEY_DIM, generator=g),
        generator=torch.Generator().manual_seed(seed),
        pseudo_labels=torch.softmax(torch.randn(1, T * N, generator=g), dim=-1),
    )
    return torch.randn(1, T * N, D, generator=g), ctx


@pytest.mark.parametrize("reducer_id", reducers.available())
def test_reducer_latency(benchmark, reducer_results: list, reducer_id: str) -> None:
    torch.set_num_threads(1)
    # every reducer takes the key width for its MAC count (reducers.api.Reducer): the inputs' one
    reducer = reducers.create(reducer_id, budget=BUDGET, dim=D, frames=T, tokens_per_frame=N,
                              text_dim=TEXT_DIM, key_dim=KEY_DIM).eval()
    tokens, ctx = paper_inputs()

    def fresh_inputs():  # untimed: a context with empty output slots and a re-seeded generator
        return (tokens, dataclasses.replace(ctx.fresh(), generator=torch.Generator().manual_seed(0))), {}

    with torch.inference_mode():
        rounds = ROUNDS if target_ms(reducer_id) is not None else ROUNDS_NO_TARGET
        out = benchmark.pedantic(reducer.reduce, setup=fresh_inputs, rounds=rounds, warmup_rounds=WARMUP,
                                 iterations=1)
    assert out.shape == (1, reducer.output_count(T, N), D)
    macs = reducer.macs(T, N, D)
    benchmark.extra_info.update(macs=macs, target_ms=target_ms(reducer_id), learned=reducer.learned,
                                key_dim=KEY_DIM, threads=torch.get_num_threads())
    if benchmark.stats is not None:  # None under --benchmark-disable
        median_ms, min_ms = benchmark.stats.stats.median * 1e3, benchmark.stats.stats.min * 1e3
        benchmark.extra_info["median_ms"] = median_ms
        reducer_results.append(dict(reducer=reducer_id, median_ms=median_ms, min_ms=min_ms, macs=macs,
                                    target_ms=target_ms(reducer_id)))
