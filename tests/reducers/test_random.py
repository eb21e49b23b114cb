"""Random oracles: the output is exactly the generator's draw, sorted, and uniform."""

from __future__ import annotations

import pytest
import torch

import reducers
from reducers import Context, frame_budgets


@pytest.mark.parametrize("allocation", ["frame", "global"])
def test_output_is_the_generators_draw_in_sorted_order(allocation: str) -> None:
    T, N, budget, seed = 3, 16, 10, 123
    x = torch.randn(2, T * N, 4)
    ctx = Context(T=T, N=N, generator=torch.Generator().manual_seed(seed))
    out = reducers.create("random", budget=budget, allocation=allocation).reduce(x, ctx)
    noise = torch.rand(2, T * N, generator=torch.Generator().manual_seed(seed))
    if allocation == "global":
        want = noise.topk(budget, dim=-1).indices.sort(dim=-1).values
    else:
        want = torch.cat([t * N + noise[:, t * N:(t + 1) * N].topk(k, dim=-1).indices.sort(dim=-1).values
                          for t, k in enumerate(frame_budgets(budget, T)) if k], dim=1)
    assert torch.equal(ctx.source_index, want)
    assert (want.diff(dim=1) > 0).all()
    assert torch.equal(out, x.gather(1, want[..., None].expand(-1, -1, 4)))


def test_draws_are_uniform_over_subsets() -> None:
    """4 tokens, keep 2: 6000 draws (one batch) give each of the 6 pairs about 1/6 of the time."""
    draws = 6000
    ctx = Context(T=1, N=4, generator=torch.Generator().manual_seed(0))
    reducers.create("random", budget=2).reduce(torch.zeros(draws, 4, 1), ctx)
    pair_id = ctx.source_index[:, 0] * 4 + ctx.source_index[:, 1]
    counts = torch.bincount(pair_id, minlength=16)[[1, 2, 3, 6, 7, 11]].float()
    assert counts.sum() == draws
    assert (counts / draws - 1 / 6).abs().max() < 0.02  # binomial sd is 0.005


def test_seeds_change_the_subset() -> None:
    x = torch.randn(1, 100, 4)
    picks = []
    for seed in range(3):
        ctx = Context(T=1, N=100, generator=torch.Generator().manual_seed(seed))
        reducers.create("random", budget=10).reduce(x, ctx)
        picks.append(ctx.source_index.tolist())
    assert picks[0] != picks[1] != picks[2]


def test_generator_must_be_a_torch_generator() -> None:
    with pytest.raises(ValueError, match="generator"):
        reducers.create("random", budget=2).reduce(torch.zeros(1, 4, 1), Context(T=1, N=4, generator=0))
