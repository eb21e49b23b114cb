"""DivPrune oracles: the picks equal a direct evaluation of the greedy max-min rule; no repeats."""

from __future__ import annotations

import pytest
import torch

import reducers
from reducers import Context, frame_budgets
from reducers.divprune import divprune_select


def greedy_max_min(x: torch.Tensor, k: int) -> list[int]:
    """The rule written out directly (fp64, Python loops): start from the token farthest from its nearest
    other token, then repeatedly take the unpicked token whose nearest picked token is farthest."""
    x = x.double()
    xn = x / x.norm(dim=-1, keepdim=True)
    dist = (1 - xn @ xn.T).tolist()
    n = len(dist)
    isolation = [min(dist[i][j] for i in range(n) if i != j) if n > 1 else 0.0 for j in range(n)]
    picks = [max(range(n), key=lambda j: isolation[j])]
    while len(picks) < k:
        rest = [j for j in range(n) if j not in picks]
        picks.append(max(rest, key=lambda j: min(dist[s][j] for s in picks)))
    return picks


@pytest.mark.parametrize("seed", range(4))
def test_picks_equal_the_direct_rule(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, 20, 6, generator=g)
    picks = divprune_select(x, 9)
    assert picks.tolist() == [greedy_max_min(x[i], 9) for i in range(3)]


@pytest.mark.parametrize("allocation", ["frame", "global"])
def test_reducer_keeps_the_direct_rule_tokens_in_raster_order(allocation: str) -> None:
    T, N, budget = 3, 16, 11
    x = torch.randn(2, T * N, 8, generator=torch.Generator().manual_seed(5))
    ctx = Context(T=T, N=N)
    out = reducers.create("divprune", budget=budget, allocation=allocation).reduce(x, ctx)
    for b in range(2):
        if allocation == "global":
            want = sorted(greedy_max_min(x[b], budget))
        else:
            want = [t * N + j for t, k in enumerate(frame_budgets(budget, T))
                    for j in sorted(greedy_max_min(x[b, t * N : (t + 1) * N], k))]
        assert ctx.source_index[b].tolist() == want
        assert torch.equal(out[b], x[b, want])  # the tokens themselves, unchanged


def test_duplicates_are_never_picked_twice() -> None:
    """5 distinct tokens, each repeated 4 times: the first 5 picks are the 5 distinct values, then the
    duplicates follow, and no index ever repeats (the official argmax would re-pick index 0)."""
    distinct = torch.randn(5, 8, generator=torch.Generator().manual_seed(0))
    x = distinct.repeat(4, 1)[torch.randperm(20, generator=torch.Generator().manual_seed(1))][None]
    picks = divprune_select(x, 20)[0]
    assert len(set(picks.tolist())) == 20
    first_values = x[0, picks[:5]]
    assert torch.cdist(first_values, first_values).add(torch.eye(5)).min() > 1e-3  # pairwise distinct


def test_all_identical_tokens_still_give_distinct_picks() -> None:
    x = torch.ones(2, 9, 4)
    picks = divprune_select(x, 9)
    assert (picks.sort(dim=-1).values == torch.arange(9)).all()
