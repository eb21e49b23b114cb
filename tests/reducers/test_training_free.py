"""Rules shared by the training-free reducers: frame-major raster order, per-frame budgets, the global
option, bad signal values, bf16 selections exact, and `macs` equal to what torch counts."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from reducer_contract import build, make_inputs
from torch.utils.flop_counter import FlopCounterMode

import reducers
from reducers import frame_budgets

TRAINING_FREE = ["random", "tome", "prumerge", "divprune", "visionzip", "hired"]
WITH_GLOBAL = ["random", "tome", "prumerge", "divprune", "visionzip"]
SELECTIONS = ["random", "divprune", "hired"]  # outputs are input tokens, unchanged
T, N, D = 3, 16, 8


def test_the_list_is_complete() -> None:
    assert set(TRAINING_FREE) <= set(reducers.available())
    assert all(not reducers.get_class(i).learned for i in TRAINING_FREE)


@pytest.mark.parametrize("reducer_id", TRAINING_FREE)
@pytest.mark.parametrize("budget", [1, 2, 7, 13, 48])
def test_frame_major_raster_order_and_per_frame_budgets(reducer_id: str, budget: int) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=budget)
    tokens, ctx = make_inputs(2, T, N, D, seed=budget)
    reducer.reduce(tokens, ctx)
    src = ctx.source_index
    assert (src >= 0).all() and (src < T * N).all()
    frame = src // N
    assert (frame.diff(dim=1) >= 0).all()  # frame-major
    if reducer_id == "prumerge":  # the summary token closes each frame; the others are sorted
        budgets = [k for k in frame_budgets(budget, T) if k]
        last = torch.tensor(budgets).cumsum(0) - 1
        keep = torch.ones(src.shape[1], dtype=torch.bool)
        keep[last] = False
        src, frame = src[:, keep], frame[:, keep]
    assert ((src.diff(dim=1) > 0) | (frame.diff(dim=1) > 0)).all()  # raster order within a frame
    if reducer_id != "hired":  # hired allocates by importance; the others by frame_budgets
        counts = torch.stack([torch.bincount(f, minlength=T) for f in ctx.source_index // N])
        assert (counts == torch.tensor(frame_budgets(budget, T))).all()


@pytest.mark.parametrize("reducer_id", WITH_GLOBAL)
def test_global_allocation_may_take_any_frame(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=10, allocation="global")
    tokens, ctx = make_inputs(2, T, N, D, seed=0)
    ctx.attn_received[:, :N] *= 50  # frame 0 dominates the attention
    assert reducer.reduce(tokens, ctx).shape == (2, 10, D)
    assert ctx.source_index.shape == (2, 10) and (ctx.source_index < T * N).all()
    with pytest.raises(ValueError, match="allocation"):
        build(reducer_id, T=T, N=N, D=D, budget=10, allocation="frames")


@pytest.mark.parametrize("reducer_id", ["prumerge", "visionzip", "hired", "tome"])
def test_bad_signal_values_are_named(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=6)
    for name in sorted(reducer.signals):
        tokens, ctx = make_inputs(2, T, N, D, seed=0)
        broken = getattr(ctx, name).clone()
        broken[1, 4] = float("nan")
        with pytest.raises(ValueError, match=f"ctx.{name} contains NaN"):
            reducer.reduce(tokens, dataclasses.replace(ctx, **{name: broken}))
    if "attn_received" in reducer.signals:
        tokens, ctx = make_inputs(2, T, N, D, seed=0)
        with pytest.raises(ValueError, match="non-negative"):
            reducer.reduce(tokens, dataclasses.replace(ctx, attn_received=-ctx.attn_received))


@pytest.mark.parametrize("reducer_id", SELECTIONS)
def test_selections_return_the_input_tokens_bit_for_bit(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=7)
    tokens, ctx = make_inputs(2, T, N, D, seed=3, dtype=torch.bfloat16)
    out = reducer.reduce(tokens, ctx)
    assert out.dtype == torch.bfloat16
    assert torch.equal(out, tokens.gather(1, ctx.source_index[..., None].expand(-1, -1, D)))


@pytest.mark.parametrize("reducer_id", ["tome", "prumerge", "visionzip"])
def test_merges_equal_their_source_map(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=11)
    tokens, ctx = make_inputs(2, T, N, D, seed=4)
    out = reducer.reduce(tokens, ctx)
    torch.testing.assert_close(out, ctx.source_map @ tokens, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "reducer_id, allocation",
    [(i, "frame") for i in TRAINING_FREE] + [(i, "global") for i in WITH_GLOBAL],
)
def test_macs_equal_what_torch_counts(reducer_id: str, allocation: str) -> None:
    """`macs` is analytic; FlopCounterMode counts the matmuls actually run (2 FLOPs per MAC)."""
    hparams: dict[str, object] = {"allocation": allocation} if reducer_id in WITH_GLOBAL else {}
    for t, n, budget in ((3, 16, 7), (2, 25, 50), (4, 9, 3)):
        reducer = build(reducer_id, T=t, N=n, D=D, budget=budget, **hparams)
        tokens, ctx = make_inputs(1, t, n, D, seed=0)
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            reducer.reduce(tokens, ctx)
        assert counter.get_total_flops() == 2 * reducer.macs(t, n, D)
