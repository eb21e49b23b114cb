"""The reducer contract as reusable checks, for every registered reducer (and third-party ones).

`check_contract(id, T=, N=, D=, budget=)` builds the reducer for a geometry, feeds it a full `Context`
(every signal in `reducers.api.SIGNALS`) and checks: exact output shape; dtype and device kept (float32
and bfloat16); finite output; batch independence; the same generator seed gives the same output, also
when called twice on one module; `ctx.source_index` / `ctx.source_map` shapes and ranges when set.
`check_gradients` checks that training reaches every parameter of a learned reducer.
Used by test_contract.py and test_adding_a_reducer.py (the README example).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

import reducers
from reducers import Context, Reducer

TEXT_DIM = 12  # width of ctx.text_embeds (the reducers get it as `text_dim`)
TEXT_LEN = 5  # instruction tokens, the last two padded in every element but the first
KEY_DIM = 16  # width of ctx.keys
FLOAT_SIGNALS = ("text_embeds", "attn_received", "keys", "pseudo_labels")


def build(reducer_id: str, *, T: int, N: int, D: int, budget: int, **hparams: object) -> Reducer:
    """The reducer `reducer_id` sized for this geometry (keys KEY_DIM wide, as make_inputs), in eval mode."""
    reducer = reducers.create(
        reducer_id, budget=budget, dim=D, frames=T, tokens_per_frame=N, text_dim=TEXT_DIM, key_dim=KEY_DIM,
        **hparams,
    )
    return reducer.eval()


def make_inputs(
    B: int, T: int, N: int, D: int, *, seed: int, dtype: torch.dtype = torch.float32, training: bool = False
) -> tuple[Tensor, Context]:
    """Random tokens [B, T*N, D] and a Context holding every signal (generator seeded with `seed`)."""
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(B, T * N, D, generator=g)
    text_mask = torch.ones(B, TEXT_LEN, dtype=torch.bool)
    text_mask[1:, -2:] = False
    attn = torch.rand(B, T * N, generator=g) + 0.05  # attention received: positive, sums to 1 per element
    ctx = Context(
        T=T,
        N=N,
        text_embeds=torch.randn(B, TEXT_LEN, TEXT_DIM, generator=g).to(dtype),
        text_mask=text_mask,
        attn_received=(attn / attn.sum(-1, keepdim=True)).to(dtype),
        keys=torch.randn(B, T * N, KEY_DIM, generator=g).to(dtype),
        generator=torch.Generator().manual_seed(seed),
        pseudo_labels=torch.softmax(torch.randn(B, T * N, generator=g), dim=-1).to(dtype),
        training=training,
    )
    return tokens.to(dtype), ctx


def reseeded(ctx: Context, seed: int) -> Context:
    """ctx with cleared output slots and a generator reset to `seed`."""
    return dataclasses.replace(ctx.fresh(), generator=torch.Generator().manual_seed(seed))


def element(ctx: Context, b: int, seed: int) -> Context:
    """The context of batch element b alone."""
    sliced = {name: getattr(ctx, name)[b : b + 1] for name in (*FLOAT_SIGNALS, "text_mask")}
    return dataclasses.replace(reseeded(ctx, seed), **sliced)


def with_element_replaced(tokens: Tensor, ctx: Context, b: int, seed: int) -> tuple[Tensor, Context]:
    """tokens and ctx with element b's tokens and signals replaced by other random values."""
    other_tokens, other = make_inputs(tokens.shape[0], ctx.T, ctx.N, tokens.shape[2], seed=seed + 7919,
                                      dtype=tokens.dtype)
    tokens = tokens.clone()
    tokens[b] = other_tokens[b]
    changed = {}
    for name in (*FLOAT_SIGNALS, "text_mask"):
        value = getattr(ctx, name).clone()
        value[b] = getattr(other, name)[b]
        changed[name] = value
    return tokens, dataclasses.replace(reseeded(ctx, seed), **changed)


def check_output(reducer: Reducer, tokens: Tensor, ctx: Context, out: Tensor) -> None:
    """Shape, dtype, device, finiteness, and the source slots."""
    b, tn, d = tokens.shape
    count = reducer.output_count(ctx.T, ctx.N)
    assert out.shape == (b, count, d), f"{reducer.id}: shape {tuple(out.shape)} != {(b, count, d)}"
    assert out.dtype == tokens.dtype, f"{reducer.id}: dtype {out.dtype} != {tokens.dtype}"
    assert out.device == tokens.device
    assert torch.isfinite(out).all(), f"{reducer.id}: non-finite output"
    if ctx.source_index is not None:
        src = ctx.source_index
        assert src.shape == (b, count) and src.dtype == torch.long, f"{reducer.id}: source_index {src.shape}"
        assert ((src >= -1) & (src < tn)).all(), f"{reducer.id}: source_index out of [-1, T*N)"
    if ctx.source_map is not None:
        smap = ctx.source_map
        assert smap.shape == (b, count, tn), f"{reducer.id}: source_map {tuple(smap.shape)}"
        assert torch.isfinite(smap).all()
        if ctx.source_index is not None:  # the representative of an output contributes to it
            has_source = ctx.source_index >= 0
            weight = smap.gather(2, ctx.source_index.clamp_min(0)[..., None])[..., 0]
            assert (weight[has_source] > 0).all(), f"{reducer.id}: representative has no weight in source_map"


def check_contract(
    reducer_id: str, *, T: int, N: int, D: int, budget: int, seed: int = 0, B: int = 2
) -> None:
    """Every contract check for one reducer and geometry (see the module docstring)."""
    reducer = build(reducer_id, T=T, N=N, D=D, budget=budget)
    tokens, ctx = make_inputs(B, T, N, D, seed=seed)
    with torch.no_grad():
        out = reducer.reduce(tokens, ctx)
        check_output(reducer, tokens, ctx, out)

        # The same generator seed gives the same output: from a new context, and twice on one module.
        again = reducer.reduce(tokens, reseeded(ctx, seed))
        assert torch.equal(out, again), f"{reducer_id}: not deterministic for the same generator seed"
        _, ctx_copy = make_inputs(B, T, N, D, seed=seed)
        assert torch.equal(out, reducer.reduce(tokens, ctx_copy))

        # Batch independence.
        if reducer.stochastic:
            changed_tokens, changed_ctx = with_element_replaced(tokens, ctx, 1, seed)
            changed = reducer.reduce(changed_tokens, changed_ctx)
            assert torch.equal(out[0], changed[0]), f"{reducer_id}: element 0 depends on element 1"
        else:
            for b in range(B):
                single = reducer.reduce(tokens[b : b + 1], element(ctx, b, seed))
                torch.testing.assert_close(single[0], out[b], atol=1e-5, rtol=1e-4,
                                           msg=f"{reducer_id}: batched != element {b} alone")

        # bfloat16 in, bfloat16 out (learned reducers are cast with .to).
        bf16 = build(reducer_id, T=T, N=N, D=D, budget=budget).to(torch.bfloat16)
        tokens16, ctx16 = make_inputs(B, T, N, D, seed=seed, dtype=torch.bfloat16)
        check_output(bf16, tokens16, ctx16, bf16.reduce(tokens16, ctx16))


def check_gradients(reducer_id: str, *, T: int, N: int, D: int, budget: int, seed: int = 0) -> None:
    """A training step reaches every trainable parameter with a non-zero gradient."""
    reducer = build(reducer_id, T=T, N=N, D=D, budget=budget).train()
    tokens, ctx = make_inputs(2, T, N, D, seed=seed, training=True)
    out = reducer.reduce(tokens, ctx)
    loss = out.float().sum() + sum(ctx.aux_losses.values())
    loss.backward()
    for name, param in reducer.named_parameters():
        if param.requires_grad:
            assert param.grad is not None, f"{reducer_id}: no gradient reaches {name}"
            assert param.grad.abs().sum() > 0, f"{reducer_id}: gradient of {name} is all zero"


# ---------------------------------------------------------------------------------------------- MAC counts
def fvcore_macs(module: torch.nn.Module, *inputs: Tensor) -> int:
    """fvcore's MAC count of module(*inputs), LayerNorm zeroed (reducers' `macs()` count matmuls only)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fvcore's import-time deprecations, tracer warnings (top-k, checks)
        from fvcore.nn import FlopCountAnalysis

        fca = FlopCountAnalysis(module, inputs).set_op_handle("aten::layer_norm", lambda i, o: 0)
        fca.unsupported_ops_warnings(False).uncalled_modules_warnings(False)
        return int(fca.total())


def text_context(
    T: int, N: int, B: int = 2, L: int = 5, Dt: int = 12, real=(5, 3), seed: int = 0, **kw
) -> Context:
    """A Context with random instruction embeddings [B, L, Dt], right-padded mask (`real` tokens a row)."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.arange(L)[None, :] < torch.tensor(real)[:, None]
    return Context(T=T, N=N, text_embeds=torch.randn(B, L, Dt, generator=g), text_mask=mask, **kw)


class TextReduceCall(torch.nn.Module):
    """Traceable wrapper: (tokens, text_embeds, text_mask) -> reducer.reduce(tokens, Context(T, N, text))."""

    def __init__(self, reducer: Reducer, T: int, N: int) -> None:
        super().__init__()
        self.reducer, self.T, self.N = reducer, T, N  # a submodule, so tracing sees its parameters

    def forward(self, x: Tensor, emb: Tensor, mask: Tensor) -> Tensor:
        return self.reducer.reduce(x, Context(T=self.T, N=self.N, text_embeds=emb, text_mask=mask))


def text_reducer_macs(reducer: Reducer, T: int, N: int, D: int, L: int) -> int:
    """fvcore's count of one text-conditioned reduction, batch 1, L real instruction tokens."""
    ctx = text_context(T, N, B=1, L=L, real=(L,))
    call = TextReduceCall(reducer, T, N)
    return fvcore_macs(call, torch.randn(1, T * N, D), ctx.text_embeds, ctx.text_mask)
