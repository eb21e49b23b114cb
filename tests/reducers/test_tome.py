"""ToMe oracles: the step equals the official algorithm, the 50%-per-step cap, size-weighted means."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import reducers
import reducers.tome as tome
from reducers import Context, frame_budgets


def official_step(x: torch.Tensor, metric: torch.Tensor, size: torch.Tensor, r: int):
    """One step of ToMe's bipartite_soft_matching + merge_wavg (merge.py, no protected token),
    transcribed for comparison: x [G, t, C], metric [G, t, Cm], size [G, t, 1]."""
    metric = metric / metric.norm(dim=-1, keepdim=True)
    a, b = metric[..., ::2, :], metric[..., 1::2, :]
    node_max, node_idx = (a @ b.transpose(-1, -2)).max(dim=-1)
    edge_idx = node_max.argsort(dim=-1, descending=True)[..., None]
    unm_idx, src_idx = edge_idx[..., r:, :], edge_idx[..., :r, :]
    dst_idx = node_idx[..., None].gather(dim=-2, index=src_idx)

    def merge(v, mode):
        src, dst = v[..., ::2, :], v[..., 1::2, :]
        n, t1, c = src.shape
        unm = src.gather(dim=-2, index=unm_idx.expand(n, t1 - r, c))
        src = src.gather(dim=-2, index=src_idx.expand(n, r, c))
        return torch.cat([unm, dst.scatter_reduce(-2, dst_idx.expand(n, r, c), src, reduce=mode)], dim=1)

    new_size = merge(size, "sum")
    return merge(x * size, "sum") / new_size, new_size


def start_state(keys: torch.Tensor) -> tome.MergeState:
    g, n, _ = keys.shape
    ar = torch.arange(n).expand(g, n)
    return tome.MergeState(sums=torch.cat([keys, torch.ones(g, n, 1)], dim=-1), group_of=ar)


def member_means(x: torch.Tensor, state: tome.MergeState) -> torch.Tensor:
    """The features of the merged tokens from the tracked sources: the mean over each one's members."""
    return tome.source_map(state) @ x


@pytest.mark.parametrize("t, r", [(16, 8), (17, 8), (25, 5), (9, 1)])
def test_one_step_equals_the_official_merge(t: int, r: int) -> None:
    g = torch.Generator().manual_seed(t * 100 + r)
    x, keys = torch.randn(3, t, 6, generator=g), torch.randn(3, t, 4, generator=g)
    state = tome.bipartite_merge_step(start_state(keys), r)
    want_x, want_size = official_step(x, keys, torch.ones(3, t, 1), r)
    torch.testing.assert_close(member_means(x, state), want_x)
    torch.testing.assert_close(state.size, want_size[..., 0])


def test_two_steps_equal_two_official_steps_on_the_merged_keys() -> None:
    """Step 2 matches on the size-weighted mean keys, as merge_wavg applied to the keys would give."""
    g = torch.Generator().manual_seed(9)
    x, keys = torch.randn(2, 20, 6, generator=g), torch.randn(2, 20, 4, generator=g)
    state = tome.bipartite_merge_step(tome.bipartite_merge_step(start_state(keys), 10), 4)
    x1, size1 = official_step(x, keys, torch.ones(2, 20, 1), 10)
    keys1, _ = official_step(keys, keys, torch.ones(2, 20, 1), 10)
    x2, size2 = official_step(x1, keys1, size1, 4)
    torch.testing.assert_close(member_means(x, state), x2)
    torch.testing.assert_close(state.size, size2[..., 0])


def test_schedule_examples_from_the_spec() -> None:
    assert tome.merge_schedule(576, 64) == [288, 144, 72, 8]
    assert tome.merge_schedule(100, 30) == [50, 20]
    assert tome.merge_schedule(400, 120) == [200, 80]
    assert tome.merge_schedule(100, 4) == [50, 25, 12, 6, 3]
    assert tome.merge_schedule(5, 5) == []


@settings(max_examples=30, deadline=None, derandomize=True)
@given(n=st.integers(1, 300), data=st.data())
def test_schedule_caps_each_step_at_half_and_ends_at_k(n: int, data: st.DataObject) -> None:
    k = data.draw(st.integers(1, n))
    t = n
    for r in tome.merge_schedule(n, k):
        assert 1 <= r <= t // 2
        t -= r
    assert t == k


def test_a_step_never_removes_more_than_half() -> None:
    state = start_state(torch.randn(1, 10, 3))
    with pytest.raises(ValueError, match="t//2"):
        tome.bipartite_merge_step(state, 6)


def test_reducer_merges_with_at_most_half_per_step(monkeypatch: pytest.MonkeyPatch) -> None:
    steps: list[tuple[int, int]] = []
    real_step = tome.bipartite_merge_step

    def spy(state: tome.MergeState, r: int) -> tome.MergeState:
        steps.append((state.size.shape[1], r))
        return real_step(state, r)

    monkeypatch.setattr(tome, "bipartite_merge_step", spy)
    x, keys = torch.randn(1, 400, 8), torch.randn(1, 400, 4)
    reducers.create("tome", budget=120, allocation="global").reduce(x, Context(T=4, N=100, keys=keys))
    assert steps == [(400, 200), (200, 80)]


@pytest.mark.parametrize("allocation", ["frame", "global"])
def test_size_weighted_merge_keeps_the_total(allocation: str) -> None:
    """sum over outputs of size * value == sum over inputs, and every output is its members' mean."""
    T, N, budget = 3, 16, 7
    g = torch.Generator().manual_seed(0)
    x, keys = torch.randn(2, T * N, 8, generator=g), torch.randn(2, T * N, 5, generator=g)
    ctx = Context(T=T, N=N, keys=keys)
    out = reducers.create("tome", budget=budget, allocation=allocation).reduce(x, ctx)
    members = ctx.source_map > 0  # [B, K, T*N]
    size = members.sum(-1)  # tokens merged into each output
    assert (members.sum(1) == 1).all()  # every input is in exactly one output
    torch.testing.assert_close((size[..., None] * out).sum(1), x.sum(1), atol=1e-4, rtol=1e-5)
    means = (members.float() @ x) / size[..., None]
    torch.testing.assert_close(out, means, atol=1e-5, rtol=1e-5)
    if allocation == "frame":  # frames never merge with each other
        frame_of_input = torch.arange(T * N) // N
        per_frame = torch.tensor(frame_budgets(budget, T))
        frame_of_output = torch.repeat_interleave(torch.arange(T), per_frame)
        same_frame = frame_of_output[:, None] == frame_of_input[None, :]
        assert not (members & ~same_frame).any()


def test_outputs_are_ordered_by_smallest_source() -> None:
    g = torch.Generator().manual_seed(1)
    x, keys = torch.randn(2, 64, 8, generator=g), torch.randn(2, 64, 4, generator=g)
    ctx = Context(T=1, N=64, keys=keys)
    reducers.create("tome", budget=10).reduce(x, ctx)
    first = torch.where(ctx.source_map > 0, torch.arange(64).float(), float("inf")).amin(-1)
    assert torch.equal(first.long(), ctx.source_index)
    assert (ctx.source_index.diff(dim=1) > 0).all()


def test_identical_tokens_merge_into_their_mean() -> None:
    """Pairs of equal keys are each other's best match: the first step merges exactly those pairs."""
    keys = torch.randn(1, 4, 3).repeat_interleave(2, dim=1)  # positions (0,1), (2,3), ... share a key
    x = torch.randn(1, 8, 5)
    ctx = Context(T=1, N=8, keys=keys)
    out = reducers.create("tome", budget=4).reduce(x, ctx)
    torch.testing.assert_close(out, x.reshape(1, 4, 2, 5).mean(2))
    assert ctx.source_index.tolist() == [[0, 2, 4, 6]]
