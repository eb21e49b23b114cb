"""Q-Former (LMDrive / InstructBLIP style): shapes, text mask, the instruction, per-frame queries, MACs."""

import math

import pytest
import torch
from reducer_contract import text_context, text_reducer_macs

import reducers
from reducers import Context
from reducers.qformer import reassociated_cross_attention


def make(T=3, N=9, D=16, budget=7, Dt=12, **kw):
    torch.manual_seed(0)
    return reducers.create("qformer", budget=budget, dim=D, frames=T, tokens_per_frame=N, text_dim=Dt, **kw)


def test_generic_contract():
    assert "qformer" in reducers.available()
    for T, N, D, budget in [(1, 4, 8, 3), (3, 9, 16, 7), (4, 16, 8, 64), (2, 25, 32, 5)]:
        r = make(T, N, D, budget)
        assert r.learned and r.signals == {"text_embeds", "text_mask"}
        x = torch.randn(2, T * N, D)
        ctx = text_context(T, N)
        out = r.reduce(x, ctx)
        assert out.shape == (2, budget, D) and torch.isfinite(out).all()
        assert (ctx.source_index == -1).all() and ctx.source_index.shape == (2, budget)
        one = Context(T=T, N=N, text_embeds=ctx.text_embeds[1:], text_mask=ctx.text_mask[1:])
        torch.testing.assert_close(r.reduce(x[1:], one), out[1:], rtol=1e-5, atol=1e-5)  # batch independence
        bf = r.to(torch.bfloat16).reduce(x.bfloat16(), text_context(T, N))
        assert bf.dtype == torch.bfloat16 and torch.isfinite(bf).all()
    r = make()
    ctx = text_context(3, 9, training=True)
    out = r.reduce(torch.randn(2, 27, 16), ctx)
    (out.sum() + sum(ctx.aux_losses.values())).backward()
    for name, p in r.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_bad_input_raises():
    r = make()
    x = torch.randn(2, 27, 16)
    with pytest.raises(ValueError, match="text_embeds"):
        r.reduce(x, Context(T=3, N=9))
    with pytest.raises(ValueError, match="built for"):
        r.reduce(torch.randn(2, 36, 16), text_context(4, 9))
    ones = torch.ones(2, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match="Dt=12"):
        r.reduce(x, Context(T=3, N=9, text_embeds=torch.randn(2, 5, 7), text_mask=ones))
    with pytest.raises(ValueError, match="text_mask must be"):
        r.reduce(x, Context(T=3, N=9, text_embeds=torch.randn(2, 5, 12), text_mask=ones[:, :4]))
    with pytest.raises(ValueError, match="bool"):
        r.reduce(x, Context(T=3, N=9, text_embeds=torch.randn(2, 5, 12), text_mask=torch.ones(2, 5)))
    with pytest.raises(ValueError, match="max_text_len"):
        make(max_text_len=4).reduce(x, text_context(3, 9))


def test_padded_text_positions_do_not_change_the_output():
    r = make()
    x = torch.randn(2, 27, 16)
    ctx = text_context(3, 9, real=(5, 3))
    out = r.reduce(x, ctx)
    changed = ctx.text_embeds.clone()
    changed[1, 3:] = 100 * torch.randn(2, 12)  # sample 1 has 3 real tokens
    out2 = r.reduce(x, Context(T=3, N=9, text_embeds=changed, text_mask=ctx.text_mask))
    torch.testing.assert_close(out2, out, rtol=0, atol=1e-6)
    changed[1, 2] += 1.0  # a real token does matter
    out3 = r.reduce(x, Context(T=3, N=9, text_embeds=changed, text_mask=ctx.text_mask))
    assert not torch.allclose(out3[1], out[1], atol=1e-4)


def test_instruction_changes_the_output():
    r = make()
    x = torch.randn(2, 27, 16)
    a = r.reduce(x, text_context(3, 9, seed=0))
    b = r.reduce(x, text_context(3, 9, seed=1))
    assert not torch.allclose(a, b, atol=1e-4)


def test_frames_are_independent_and_use_their_own_query_count():
    T, N, budget = 3, 9, 7  # per-frame queries 2, 2, 3
    r = make(T, N, 16, budget)
    x = torch.randn(1, T * N, 16)
    ctx = text_context(T, N, B=1, real=(5,))
    out = r.reduce(x, ctx)
    y = x.clone()
    y[:, N:2 * N] += torch.randn(N, 16)  # frame 1 only
    out_y = r.reduce(y, ctx)
    torch.testing.assert_close(out_y[:, :2], out[:, :2])  # frame 0 untouched
    assert not torch.allclose(out_y[:, 2:4], out[:, 2:4])
    torch.testing.assert_close(out_y[:, 4:], out[:, 4:])
    # the third query exists only for frame 2: changing it leaves the 2-query frames unchanged
    with torch.no_grad():
        r.query_tokens[2] += torch.randn(r.query_tokens.shape[1])
    out_q = r.reduce(x, ctx)
    torch.testing.assert_close(out_q[:, :4], out[:, :4])
    assert not torch.allclose(out_q[:, 4:], out[:, 4:])


def test_reassociated_cross_attention_equals_standard_attention():
    torch.manual_seed(0)
    B, T, h, M, dh, n, dx = 2, 3, 2, 4, 8, 11, 12
    q = torch.randn(B, T, h, M, dh)
    x = torch.randn(B, T, n, dx)
    w_k, w_v = torch.randn(h * dh, dx), torch.randn(h * dh, dx)
    b_k, b_v = torch.randn(h * dh), torch.randn(h * dh)
    out, attn = reassociated_cross_attention(q, x, w_k, w_v, b_v)
    k = (x @ w_k.T + b_k).reshape(B, T, n, h, dh).transpose(2, 3)  # the key bias cancels in the softmax
    v = (x @ w_v.T + b_v).reshape(B, T, n, h, dh).transpose(2, 3)
    ref_attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh), dim=-1)
    torch.testing.assert_close(attn, ref_attn, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out, ref_attn @ v, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("layers", [2, 4])
def test_macs_equal_fvcore(layers):
    T, N, D, budget, L = 3, 9, 16, 7, 5
    r = make(T, N, D, budget, layers=layers).eval()
    counted = text_reducer_macs(r, T, N, D, L)
    assert r.macs(T, N, D, text_len=L) == counted
