"""HiCom: exact counts for any geometry, HiCom's balanced windows, instruction guidance, text mask, MACs."""

import math

import pytest
import torch
from reducer_contract import text_context, text_reducer_macs

import reducers
from reducers import Context
from reducers.hicom import balanced_groups, local_window_index, plan_counts, sincos_3d


def make(T=3, N=9, D=16, budget=7, Dt=12, **kw):
    torch.manual_seed(0)
    return reducers.create("hicom", budget=budget, dim=D, frames=T, tokens_per_frame=N, text_dim=Dt, **kw)


def hicom_balance_divide(length, kernel):
    """A re-enactment of HiCom's `balance_divide_feature` index arithmetic (projector.py), for the cases it
    supports (overlap <= 1 per gap)."""
    split = math.ceil(length / kernel)
    no_repeat = length % split or split
    sizes = [kernel - (0 if i < no_repeat else 1) for i in range(split)]
    groups, start = [], 0
    for size in sizes:
        end = start + size
        if size < kernel:
            start -= 1
        groups.append(list(range(start, end)))
        start = end
    return groups


def test_generic_contract():
    assert "hicom" in reducers.available()
    for T, N, D, budget in [(1, 4, 8, 3), (3, 9, 16, 7), (4, 16, 8, 64), (2, 25, 32, 5), (2, 4, 8, 1)]:
        r = make(T, N, D, budget)
        x = torch.randn(2, T * N, D)
        ctx = text_context(T, N)
        out = r.reduce(x, ctx)
        assert out.shape == (2, budget, D) and torch.isfinite(out).all()
        assert (ctx.source_index == -1).all() and ctx.source_map.shape == (2, budget, T * N)
        one = Context(T=T, N=N, text_embeds=ctx.text_embeds[1:], text_mask=ctx.text_mask[1:])
        torch.testing.assert_close(r.reduce(x[1:], one), out[1:], rtol=1e-5, atol=1e-5)
        bf = r.to(torch.bfloat16).reduce(x.bfloat16(), text_context(T, N))
        assert bf.dtype == torch.bfloat16 and torch.isfinite(bf).all()
        r = make(T, N, D, budget)
        ctx = text_context(T, N, training=True)
        r.reduce(x, ctx).sum().backward()
        for name, p in r.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    with pytest.raises(ValueError, match="text_embeds"):
        make().reduce(torch.randn(1, 27, 16), Context(T=3, N=9))
    with pytest.raises(ValueError, match="grid"):
        make().reduce(torch.randn(1, 27, 16), text_context(3, 9, B=1, real=(5,), grid=(1, 9)))
    with pytest.raises(ValueError, match="built for"):
        make().reduce(torch.randn(1, 18, 16), text_context(2, 9, B=1, real=(5,)))


def test_counts_sum_to_the_budget_for_any_geometry():
    assert plan_counts(30, (10, 10), 120) == plan_counts(30, (10, 10), 120, 0.75)
    p = plan_counts(30, (10, 10), 120)
    assert (p.kt, p.ks, p.n_local, p.n_global) == (3, 4, 90, 30)  # the documented default example
    for T in (1, 2, 3, 4, 7, 10, 30):
        for grid in [(2, 2), (3, 3), (5, 5), (10, 10), (4, 6), (1, 9)]:
            for budget in (1, 2, 5, 17, 120, T * grid[0] * grid[1]):
                p = plan_counts(T, grid, budget)
                assert p.n_local + p.n_global == budget and p.n_local >= 1 and p.n_global >= 0
                assert p.n_local <= max(1, int(0.75 * budget))
                assert local_window_index(T, grid, p.kt, p.ks).shape[0] == p.n_local
    r = make(4, 16, 8, 10)
    assert r.reduce(torch.randn(1, 64, 8), text_context(4, 16, B=1, real=(5,))).shape == (1, 10, 8)


def test_balanced_groups_follow_hicom_and_cover_everything():
    for length, kernel in [(10, 4), (10, 3), (27, 3), (30, 4), (7, 3), (32, 4)]:
        assert [list(g) for g in balanced_groups(length, kernel)] == hicom_balance_divide(length, kernel)
    for length in range(1, 16):
        for kernel in range(1, length + 2):
            groups = balanced_groups(length, kernel)
            assert len(groups) == math.ceil(length / min(kernel, length))
            assert all(len(g) == min(kernel, length) for g in groups)
            assert sorted(set(i for g in groups for i in g)) == list(range(length))
    idx = local_window_index(3, (3, 3), 2, 2)  # windows 2 x 2 x 2 over a 3 x 3 x 3 grid, overlapping
    assert idx.shape == (8, 8) and (idx.unique() == torch.arange(27)).all()


def test_local_tokens_see_only_their_window_and_follow_the_instruction():
    T, N, budget = 2, 16, 10
    r = make(T, N, 16, budget, local_share=0.2)  # cap 2 local tokens: one 1 x 4 x 4 window per frame
    assert (r.plan.kt, r.plan.ks, r.plan.n_local) == (1, 4, 2)
    x = torch.randn(1, T * N, 16)
    ctx = text_context(T, N, B=1, real=(5,))
    out = r.reduce(x, ctx)
    y = x.clone()
    y[:, N:] += torch.randn(N, 16)  # frame 1 = local window 1
    out_y = r.reduce(y, ctx)
    torch.testing.assert_close(out_y[:, 0], out[:, 0])
    assert not torch.allclose(out_y[:, 1], out[:, 1])
    assert not torch.allclose(out_y[:, 2:], out[:, 2:])  # global tokens see every frame
    other = r.reduce(x, text_context(T, N, B=1, real=(5,), seed=3))
    assert not torch.allclose(other[:, :2], out[:, :2], atol=1e-4)  # local guided by the instruction
    assert not torch.allclose(other[:, 2:], out[:, 2:], atol=1e-4)  # global too (FiLM)
    assert not torch.allclose(out[0, 2], out[0, 3], atol=1e-4)  # global tokens are not all identical


def test_padded_text_positions_do_not_change_the_output():
    r = make()
    x = torch.randn(2, 27, 16)
    ctx = text_context(3, 9, real=(5, 3))
    out = r.reduce(x, ctx)
    changed = ctx.text_embeds.clone()
    changed[1, 3:] = 100 * torch.randn(2, 12)
    out2 = r.reduce(x, Context(T=3, N=9, text_embeds=changed, text_mask=ctx.text_mask))
    torch.testing.assert_close(out2, out, rtol=0, atol=1e-6)


def test_position_code_is_the_sum_of_three_sincos_tables():
    code = sincos_3d(2, (3, 4), 8)
    assert code.shape == (24, 8)
    t_only = sincos_3d(2, (1, 1), 8)  # h = w = 0 rows: table_t + table_h(0) + table_w(0)
    zero = sincos_3d(1, (1, 1), 8)[0]  # 3 x table(0)
    torch.testing.assert_close(code[12] - code[0], t_only[1] - t_only[0])  # t = 1 vs 0 at (h, w) = (0, 0)
    assert torch.allclose(zero, torch.tensor([0.0, 0, 0, 0, 3, 3, 3, 3]))


def test_macs_equal_fvcore():
    T, N, D, budget, L = 3, 9, 16, 7, 5
    r = make(T, N, D, budget).eval()
    counted = text_reducer_macs(r, T, N, D, L)
    assert r.macs(T, N, D) == counted
