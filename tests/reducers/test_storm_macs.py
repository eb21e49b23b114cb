"""SToRM MACs: the analytic `macs()` equals fvcore's count (LayerNorm handle zeroed: `macs()` counts matmul
work only), and the paper-geometry numbers follow the storm-notes arithmetic."""


import pytest
import torch
from reducer_contract import fvcore_macs

import reducers
from reducers import Context
from reducers.storm_predictor import (
    ImportancePredictor,
    PredictorConfig,
    predictor_cost_sweep,
    predictor_macs,
    predictor_parameters,
)


class ReduceCall(torch.nn.Module):
    """Traceable wrapper: tokens -> reducer.reduce(tokens, Context(T, N))."""

    def __init__(self, reducer, T, N):
        super().__init__()
        self.reducer, self.T, self.N = reducer, T, N

    def forward(self, x):
        return self.reducer.reduce(x, Context(T=self.T, N=self.N))


@pytest.mark.parametrize("kind", ["mixer", "transformer"])
@pytest.mark.parametrize("window", [True, False])
@pytest.mark.parametrize("T,N,D", [(5, 9, 16), (3, 16, 8)])
def test_predictor_macs_equal_fvcore(kind, window, T, N, D):
    torch.manual_seed(0)
    cfg = PredictorConfig(T, N, D, kind=kind, window=window)
    module = ImportancePredictor(cfg)
    assert module.macs() == fvcore_macs(module, torch.randn(1, T * N, D))
    assert predictor_parameters(kind, window, T, N, D) == sum(p.numel() for p in module.parameters())


STORM_IDS = ["storm", "storm-anchors", "storm-soft", "storm-nowindow", "storm-transformer",
             "storm-transformer-nowindow"]


@pytest.mark.parametrize("rid", STORM_IDS)
def test_reducer_macs_equal_fvcore(rid):
    T, N, D, budget = 4, 9, 16, 10  # per-frame budgets 2, 2, 3, 3: padded anchors and context
    torch.manual_seed(0)
    r = reducers.create(rid, budget=budget, dim=D, frames=T, tokens_per_frame=N).eval()
    assert r.macs(T, N, D) == fvcore_macs(ReduceCall(r, T, N), torch.randn(1, T * N, D))


@pytest.mark.parametrize("rid", STORM_IDS)
def test_importance_predictor_macs_are_the_predictors_alone(rid):
    """What a report plots against T (Table VI): the predictor module's own count, the rest is the ACM."""
    T, N, D, budget = 4, 9, 16, 10
    r = reducers.create(rid, budget=budget, dim=D, frames=T, tokens_per_frame=N)
    assert r.importance_predictor_macs(T, N, D) == r.predictor.macs()
    v = r.variant
    assert r.importance_predictor_macs(T, N, D) == predictor_macs(v.predictor, v.window, T, N, D)
    assert r.macs(T, N, D) >= r.importance_predictor_macs(T, N, D)


def test_reducers_without_a_predictor_report_none():
    assert reducers.create("tome", budget=10, dim=16, frames=4, tokens_per_frame=9
                           ).importance_predictor_macs(4, 9, 16) is None


def test_paper_geometry_matches_the_notes_arithmetic():
    # storm-notes.md: windowed token mixing 30 x (600*300*256 + 100*600*256) and channel mixing
    # 3000 x 2*256*512 per block, 4 blocks (+ W5: 3000 x 256).
    token, channel = 30 * (600 * 300 * 256 + 100 * 600 * 256), 3000 * 2 * 256 * 512
    assert predictor_macs("mixer", True, 30, 100, 256) == 4 * (token + channel) + 3000 * 256
    assert round(predictor_macs("mixer", True, 30, 100, 256) / 1e9, 1) == 10.5
    no_window_token = 256 * (6000 * 3000 + 3000 * 6000)
    assert predictor_macs("mixer", False, 30, 100, 256) == 4 * (no_window_token + channel) + 3000 * 256
    assert round(predictor_macs("mixer", False, 30, 100, 256) / 1e9, 1) == 40.0


def test_window_is_linear_in_T_and_full_mixing_quadratic():
    rows = {(r["design"], r["T"]): r["macs"] for r in predictor_cost_sweep((8, 16, 32))}
    for design in ("mixer+window", "transformer+window"):
        assert rows[(design, 16)] == 2 * rows[(design, 8)] and rows[(design, 32)] == 2 * rows[(design, 16)]
    for design in ("mixer", "transformer"):
        growth = rows[(design, 32)] / rows[(design, 16)]
        assert 3.0 < growth < 4.0  # quadratic term dominates, linear channel / projection terms remain
