"""README "Adding a reducer": a third-party method in a few lines, registered, created, resolved by a
wildcard, and put through the same contract checks as the built-in reducers."""

import pytest
import torch
from reducer_contract import check_contract

import reducers
from reducers import Context, Reducer, frame_budgets


@pytest.fixture
def unregister_stride():
    yield
    reducers.registry._REGISTRY.pop("stride", None)  # keep the example out of the other tests


def test_adding_a_reducer(unregister_stride):
    @reducers.register("stride")
    class Stride(Reducer):
        """Keep every (N // K_t)-th token of each frame (K_t from frame_budgets)."""

        def _reduce(self, tokens: torch.Tensor, ctx: Context) -> torch.Tensor:
            index = torch.cat([
                t * ctx.N + torch.arange(k) * ctx.N // k
                for t, k in enumerate(frame_budgets(self.budget, ctx.T))
            ]).to(tokens.device)
            ctx.source_index = index.expand(tokens.shape[0], -1)
            return tokens[:, index]

    reducer = reducers.create("stride", budget=6)
    out = reducer.reduce(torch.randn(2, 3 * 16, 8), Context(T=3, N=16))
    assert out.shape == (2, 6, 8)
    assert reducers.resolve("str*") == ["stride"]
    check_contract("stride", T=3, N=16, D=8, budget=7)
    check_contract("stride", T=2, N=9, D=16, budget=18)
