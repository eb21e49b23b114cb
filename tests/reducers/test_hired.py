"""HiRED oracles: the allocation sums exactly, honours the caps, follows importance; 2-D blocks."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import reducers
from reducers import Context
from reducers.hired import allocate_budget, block_partition, region_counts


@settings(max_examples=40, deadline=None, derandomize=True)
@given(data=st.data())
def test_allocation_is_exact_capped_and_follows_importance(data: st.DataObject) -> None:
    parts = data.draw(st.integers(1, 8))
    cap = data.draw(st.integers(1, 10))
    total = data.draw(st.integers(0, parts * cap))
    weights = torch.tensor([data.draw(st.lists(st.floats(0, 10), min_size=parts, max_size=parts))])
    counts = allocate_budget(weights, total, torch.full((parts,), cap))[0]
    assert int(counts.sum()) == total
    assert (counts >= 0).all() and (counts <= cap).all()
    for i in range(parts):  # more importance never means fewer tokens (equal caps)
        for j in range(parts):
            if weights[0, i] > weights[0, j]:
                assert counts[i] >= counts[j]


def test_allocation_is_proportional_within_one_token_when_no_cap_binds() -> None:
    weights = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 0.0, 0.0, 5.0]])
    counts = allocate_budget(weights, 17, torch.full((4,), 100))
    exact = 17 * weights / weights.sum(1, keepdim=True)
    assert ((counts - exact).abs() < 1).all()
    assert counts.sum(1).tolist() == [17, 17]


def test_capped_excess_goes_to_the_others() -> None:
    counts = allocate_budget(torch.tensor([[1.0, 1.0, 1.0, 1000.0]]), 10, torch.full((4,), 4))
    assert counts.tolist() == [[2, 2, 2, 4]]
    zero = allocate_budget(torch.zeros(1, 4), 6, torch.tensor([1, 1, 2, 2]))  # shares by capacity
    assert int(zero.sum()) == 6 and (zero <= torch.tensor([1, 1, 2, 2])).all()


def test_blocks_are_2d_not_bands() -> None:
    """The spec's re-enactment: every marked token in the top-left 12x12 quadrant of a 24x24 grid with
    2x2 sub-images gives [[144, 0], [0, 0]] (HiRED's flat reshape gives [[72, 72], [0, 0]])."""
    marked = torch.zeros(24, 24, dtype=torch.bool)
    marked[:12, :12] = True
    counts = region_counts(marked.reshape(1, -1), block_partition((24, 24), (2, 2)), 4)
    assert counts.reshape(2, 2).tolist() == [[144, 0], [0, 0]]


def test_uneven_blocks_are_rectangles_covering_the_grid() -> None:
    part = block_partition((10, 10), (3, 3)).reshape(10, 10)
    assert torch.bincount(part.reshape(-1)).tolist() == [16, 12, 12, 12, 9, 9, 12, 9, 9]
    for p in range(9):
        rows, cols = (part == p).nonzero(as_tuple=True)
        assert (part[rows.min():rows.max() + 1, cols.min():cols.max() + 1] == p).all()


@pytest.mark.parametrize("hparams", [{}, {"importance": "vote"}, {"blocks": (2, 2)}])
def test_reducer_keeps_the_allocated_top_tokens_of_each_partition(hparams: dict) -> None:
    T, N, budget = 4, 16, 14
    g = torch.Generator().manual_seed(0)
    x, attn = torch.randn(2, T * N, 8, generator=g), torch.rand(2, T * N, generator=g)
    attn[:, 2 * N : 3 * N] *= 4  # frame 2 matters most
    hired = reducers.create("hired", budget=budget, **hparams)
    ctx = Context(T=T, N=N, attn_received=attn)
    out = hired.reduce(x, ctx)
    partition, parts = hired.partitions(ctx)
    kept = torch.zeros(2, T * N, dtype=torch.bool).scatter_(1, ctx.source_index, True)
    counts = torch.stack([torch.bincount(partition[kept[b]], minlength=parts) for b in range(2)])
    if hparams.get("importance") == "vote":
        marked = attn.argsort(dim=-1, descending=True).argsort(dim=-1) < T * N // 2
        importance = region_counts(marked, partition, parts)
    else:
        importance = torch.zeros(2, parts, dtype=torch.float64).index_add_(1, partition, attn.double())
    assert torch.equal(counts, allocate_budget(importance, budget, torch.bincount(partition)))
    for b in range(2):
        for p in range(parts):
            inside = partition == p
            kept_attn, dropped_attn = attn[b, inside & kept[b]], attn[b, inside & ~kept[b]]
            if len(kept_attn) and len(dropped_attn):
                assert kept_attn.min() >= dropped_attn.max()  # top-k within the partition
    assert torch.equal(out, x.gather(1, ctx.source_index[..., None].expand(-1, -1, 8)))
    if not hparams:
        assert counts[:, 2].min() > counts[:, [0, 1, 3]].max()  # the important frame gets the most


def test_bad_hparams_are_named() -> None:
    with pytest.raises(ValueError, match="importance"):
        reducers.create("hired", importance="max")
    with pytest.raises(ValueError, match="alpha"):
        reducers.create("hired", alpha=1.5)
    with pytest.raises(ValueError, match="blocks"):
        reducers.create("hired", budget=4, blocks=(20, 1)).reduce(torch.randn(1, 100, 4), Context(
            T=1, N=100, attn_received=torch.rand(1, 100)))
