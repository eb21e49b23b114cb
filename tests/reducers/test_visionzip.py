"""VisionZip oracles: the 54:10 split, dominant = top attention, contextual = target + mean of members."""

from __future__ import annotations

import math

import pytest
import torch

import reducers
from reducers import Context, frame_budgets
from reducers.visionzip import split_budget


def test_split_is_54_to_10_and_sums_exactly() -> None:
    assert split_budget(64) == (54, 10)
    assert split_budget(120) == (101, 19)
    assert split_budget(128) == (108, 20)
    assert split_budget(4) == (3, 1)
    for k in range(1, 500):
        dominant, contextual = split_budget(k)
        assert dominant + contextual == k and dominant == math.floor(k * 54 / 64 + 0.5)


def visionzip_direct(x: torch.Tensor, attn: torch.Tensor, keys: torch.Tensor, k: int):
    """One group, written out from the official clip_encoder.py steps (loops, no batching).
    Returns (outputs sorted by representative index, representatives)."""
    n = x.shape[0]
    dominant, contextual = split_budget(k)
    dom = attn.topk(dominant).indices.tolist()
    outputs = {i: x[i] for i in dom}
    if contextual:
        rest = [i for i in range(n) if i not in dom]
        step = max(1, len(rest) // contextual)
        targets = rest[::step][:contextual]
        members = [i for i in rest if i not in targets]
        kn = keys / keys.norm(dim=-1, keepdim=True)
        assigned: dict[int, list[int]] = {t: [] for t in targets}
        for m in members:
            assigned[targets[int((kn[targets] @ kn[m]).argmax())]].append(m)
        for t, group in assigned.items():
            outputs[t] = x[t] + (x[group].mean(0) if group else 0)
    reps = sorted(outputs)
    return torch.stack([outputs[i] for i in reps]), reps


@pytest.mark.parametrize("allocation", ["frame", "global"])
def test_reducer_equals_the_direct_algorithm(allocation: str) -> None:
    T, N, budget = 3, 25, 17
    g = torch.Generator().manual_seed(0)
    x, keys, attn = torch.randn(2, T * N, 8, generator=g), torch.randn(2, T * N, 4, generator=g), \
        torch.rand(2, T * N, generator=g)
    ctx = Context(T=T, N=N, keys=keys, attn_received=attn)
    out = reducers.create("visionzip", budget=budget, allocation=allocation).reduce(x, ctx)
    for b in range(2):
        if allocation == "global":
            want, reps = visionzip_direct(x[b], attn[b], keys[b], budget)
        else:
            parts = [visionzip_direct(x[b, t * N:(t + 1) * N], attn[b, t * N:(t + 1) * N],
                                      keys[b, t * N:(t + 1) * N], k)
                     for t, k in enumerate(frame_budgets(budget, T))]
            want = torch.cat([p[0] for p in parts])
            reps = [t * N + i for t, p in enumerate(parts) for i in p[1]]
        torch.testing.assert_close(out[b], want)
        assert ctx.source_index[b].tolist() == reps


def test_global_120_is_101_dominant_plus_19_contextual() -> None:
    T, N = 30, 100
    g = torch.Generator().manual_seed(2)
    x, keys, attn = torch.randn(1, T * N, 8, generator=g), torch.randn(1, T * N, 4, generator=g), \
        torch.rand(1, T * N, generator=g)
    ctx = Context(T=T, N=N, keys=keys, attn_received=attn)
    out = reducers.create("visionzip", budget=120, allocation="global").reduce(x, ctx)
    top101 = set(attn[0].topk(101).indices.tolist())
    is_dominant = torch.tensor([i in top101 for i in ctx.source_index[0].tolist()])
    assert int(is_dominant.sum()) == 101
    assert torch.equal(out[0, is_dominant], x[0, ctx.source_index[0, is_dominant]])  # kept as they are
    members = (ctx.source_map[0, ~is_dominant] > 0).sum()
    assert int(members) == T * N - 101  # 19 contextual tokens absorb every non-dominant token
