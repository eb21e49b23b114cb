"""The reducer contract, for every id in `reducers.available()` (new registrations are picked up by
themselves): output shape/dtype/device, batch independence, determinism, gradients of learned reducers,
and clear errors for bad input. The checks themselves live in reducer_contract.py."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from reducer_contract import build, check_contract, check_gradients, make_inputs

import reducers

IDS = reducers.available()
LEARNED = [i for i in IDS if reducers.get_class(i).learned]
WITH_SIGNALS = [i for i in IDS if reducers.get_class(i).signals or reducers.get_class(i).train_signals]


@st.composite
def geometries(draw: st.DrawFn) -> tuple[int, int, int, int, int]:
    """(T, N, D, budget, seed): small clips; budgets anywhere in [1, T*N], often exactly T*N."""
    T = draw(st.integers(1, 4))
    N = draw(st.sampled_from([4, 9, 16, 25]))
    D = draw(st.sampled_from([8, 16, 32]))
    budget = draw(st.one_of(st.just(T * N), st.integers(1, T * N)))
    return T, N, D, budget, draw(st.integers(0, 2**16))


@pytest.mark.parametrize("reducer_id", IDS)
@settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(geometry=geometries())
@example(geometry=(3, 9, 8, 7, 1))  # budget not a multiple of T
@example(geometry=(4, 4, 16, 16, 2))  # budget = T*N: nothing dropped
@example(geometry=(4, 16, 8, 3, 3))  # budget < T: the oldest frame gets nothing
@example(geometry=(2, 25, 32, 13, 4))
def test_contract(reducer_id: str, geometry: tuple[int, int, int, int, int]) -> None:
    T, N, D, budget, seed = geometry
    check_contract(reducer_id, T=T, N=N, D=D, budget=budget, seed=seed)


@pytest.mark.parametrize("reducer_id", LEARNED)
@pytest.mark.parametrize("geometry", [(3, 16, 16, 6), (2, 25, 32, 9)])
def test_gradients_reach_every_parameter(reducer_id: str, geometry: tuple[int, int, int, int]) -> None:
    T, N, D, budget = geometry
    check_gradients(reducer_id, T=T, N=N, D=D, budget=budget)


# ---------------------------------------------------------------- bad input -> ValueError naming it
T, N, D = 2, 9, 8


@pytest.mark.parametrize("reducer_id", IDS)
def test_bad_tokens_are_rejected(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=5)
    tokens, ctx = make_inputs(2, T, N, D, seed=0)
    with pytest.raises(ValueError, match="rank 3"):
        reducer.reduce(tokens[0], ctx)
    with pytest.raises(ValueError, match="rows"):
        reducer.reduce(tokens[:, :-1], ctx)
    for bad in (float("nan"), float("inf")):
        broken = tokens.clone()
        broken[1, 3, 2] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            reducer.reduce(broken, ctx.fresh())


@pytest.mark.parametrize("reducer_id", IDS)
def test_a_generator_of_another_type_is_rejected(reducer_id: str) -> None:
    reducer = build(reducer_id, T=T, N=N, D=D, budget=5)
    tokens, ctx = make_inputs(1, T, N, D, seed=0)
    with pytest.raises(ValueError, match="ctx.generator must be a torch.Generator, got int"):
        reducer.reduce(tokens, dataclasses.replace(ctx, generator=0))


@pytest.mark.parametrize("reducer_id", IDS)
def test_bad_budgets_are_rejected(reducer_id: str) -> None:
    with pytest.raises(ValueError, match="budget"):
        build(reducer_id, T=T, N=N, D=D, budget=0)
    if not reducers.get_class(reducer_id).keeps_count:
        return  # the identity keeps every token whatever its budget
    tokens, ctx = make_inputs(1, T, N, D, seed=0)
    with pytest.raises(ValueError, match="budget"):
        build(reducer_id, T=T, N=N, D=D, budget=T * N + 1).reduce(tokens, ctx)


@pytest.mark.parametrize("reducer_id", WITH_SIGNALS)
def test_missing_signals_are_named(reducer_id: str) -> None:
    cls = reducers.get_class(reducer_id)
    for training, needed in ((False, cls.signals), (True, cls.signals | cls.train_signals)):
        reducer = build(reducer_id, T=T, N=N, D=D, budget=5).train(training)
        for name in sorted(needed):
            tokens, ctx = make_inputs(2, T, N, D, seed=0, training=training)
            with pytest.raises(ValueError, match=name):
                reducer.reduce(tokens, dataclasses.replace(ctx, **{name: None}))


def test_unknown_ids_suggest_close_ones() -> None:
    with pytest.raises(ValueError, match="did you mean 'tome'"):
        reducers.create("tom")
    with pytest.raises(ValueError, match="did you mean 'visionzip'"):
        reducers.create("visonzip")


@pytest.mark.slow
@pytest.mark.parametrize("reducer_id", IDS)
def test_paper_geometry(reducer_id: str) -> None:
    """The issue's done-check: [2, 3000, 256] with T=30, N=100 -> [2, 120, 256] (identity: all 3000)."""
    reducer = build(reducer_id, T=30, N=100, D=256, budget=120)
    tokens, ctx = make_inputs(2, 30, 100, 256, seed=0)
    with torch.no_grad():
        out = reducer.reduce(tokens, ctx)
    assert out.shape == (2, reducer.output_count(30, 100), 256)
    assert out.shape == ((2, 120, 256) if reducer.keeps_count else (2, 3000, 256))
    assert torch.isfinite(out).all()
