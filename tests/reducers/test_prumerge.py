"""PruMerge+ (fixed budget) oracles: IQR outliers kept, uniform fill, k-NN merge, summary token last."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reducers
from reducers import Context, frame_budgets
from reducers.prumerge import iqr_outliers


def prumerge_direct(x: torch.Tensor, attn: torch.Tensor, keys: torch.Tensor, k: int):
    """One group, written out from the official / EffiVLM-Bench steps with numpy percentiles and loops.
    Returns (selected indices sorted, outputs [k, D]: selected merged tokens then the summary token)."""
    n, a = x.shape[0], attn.double().numpy()
    q1, q3 = np.percentile(a, 25), np.percentile(a, 75)
    n_iqr = max(int((a > q3 + 1.5 * (q3 - q1)).sum()), 1)
    by_attention = [int(i) for i in np.argsort(-a, kind="stable")]
    if k - 1 <= n_iqr:
        selected = by_attention[: k - 1]
    else:
        selected = by_attention[:n_iqr]
        for j in range(0, n, max(1, n // (k - 1))):
            if j not in selected and len(selected) < k - 1:
                selected.append(j)
    kn = keys / keys.norm(dim=-1, keepdim=True)
    outputs = []
    for i in sorted(selected):
        others = [j for j in range(n) if j != i]
        sims = kn[others] @ kn[i]
        neighbours = [others[int(j)] for j in sims.topk(min(32, n - 1)).indices]
        outputs.append(x[i] + sum(attn[j] * x[j] for j in neighbours))  # raw attention weights
    pruned = [j for j in range(n) if j not in selected]
    outputs.append(sum(attn[j] * x[j] for j in pruned))
    return sorted(selected), torch.stack(outputs)


def planted_attention(n: int, outliers: list[int], seed: int) -> torch.Tensor:
    attn = torch.rand(n, generator=torch.Generator().manual_seed(seed)) * 0.1 + 1.0
    attn[outliers] = 5.0 + torch.arange(len(outliers), dtype=torch.float32)
    return attn / attn.sum()


def test_iqr_outliers_match_numpy_percentiles() -> None:
    attn = torch.stack([planted_attention(50, [3, 17, 40], seed) for seed in range(4)])
    for row, mask in zip(attn, iqr_outliers(attn)):
        a = row.double().numpy()
        q1, q3 = np.percentile(a, [25, 75])
        assert mask.tolist() == (a > q3 + 1.5 * (q3 - q1)).tolist()
    flat = torch.full((1, 10), 0.1)
    assert iqr_outliers(flat).sum() == 1  # no outlier: the top token still counts as one


@pytest.mark.parametrize("allocation", ["frame", "global"])
@pytest.mark.parametrize("budget", [2, 7, 17, 48])
def test_reducer_equals_the_direct_algorithm(allocation: str, budget: int) -> None:
    T, N = 3, 16
    g = torch.Generator().manual_seed(budget)
    x, keys = torch.randn(2, T * N, 8, generator=g), torch.randn(2, T * N, 4, generator=g)
    attn = torch.stack([planted_attention(T * N, [1, 20, 33, 47], seed) for seed in range(2)])
    ctx = Context(T=T, N=N, keys=keys, attn_received=attn)
    out = reducers.create("prumerge", budget=budget, allocation=allocation).reduce(x, ctx)
    groups = [(0, T * N, budget)] if allocation == "global" else [
        (t * N, (t + 1) * N, k) for t, k in enumerate(frame_budgets(budget, T)) if k]
    for b in range(2):
        want, selected = [], []
        for start, stop, k in groups:
            sel, outputs = prumerge_direct(x[b, start:stop], attn[b, start:stop], keys[b, start:stop], k)
            want.append(outputs)
            selected += [start + i for i in sel] + [None]
        torch.testing.assert_close(out[b], torch.cat(want), atol=1e-5, rtol=1e-5)
        got = ctx.source_index[b].tolist()
        assert [s for s, w in zip(got, selected) if w is not None] == [s for s in selected if s is not None]


def test_planted_outliers_are_kept_then_uniform_fill() -> None:
    n, outliers = 40, [5, 13, 27]
    attn = planted_attention(n, outliers, 0)[None]
    ctx = Context(T=1, N=n, keys=torch.randn(1, n, 4), attn_received=attn)
    reducers.create("prumerge", budget=9).reduce(torch.randn(1, n, 8), ctx)
    selected = ctx.source_index[0, :-1].tolist()
    stride = n // 8
    fill = [j for j in range(0, n, stride) if j not in outliers][: 8 - len(outliers)]
    assert selected == sorted(outliers + fill)


def test_summary_token_is_last_in_each_frame_and_holds_the_pruned_tokens() -> None:
    T, N, budget = 2, 16, 6
    x, keys, attn = torch.randn(1, T * N, 8), torch.randn(1, T * N, 4), torch.rand(1, T * N)
    ctx = Context(T=T, N=N, keys=keys, attn_received=attn)
    out = reducers.create("prumerge", budget=budget).reduce(x, ctx)
    for t, last in enumerate((2, 5)):  # frame_budgets(6, 2) == [3, 3]: rows 2 and 5 are the summaries
        frame = slice(t * N, (t + 1) * N)
        pruned = torch.ones(N, dtype=torch.bool)
        pruned[ctx.source_index[0, last - 2 : last] - t * N] = False
        want = (attn[0, frame][pruned, None] * x[0, frame][pruned]).sum(0)
        torch.testing.assert_close(out[0, last], want)
        assert torch.equal(ctx.source_map[0, last, frame], torch.where(pruned, attn[0, frame], 0.0))
