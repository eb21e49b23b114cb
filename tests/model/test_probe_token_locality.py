"""scripts/probe_token_locality.py: the ridge probes and their grouping by grid distance."""

import math

import pytest
import torch


@pytest.fixture(scope="module")
def probe(load_script):
    return load_script("probe_token_locality")


def test_ridge_recovers_a_linear_map(probe):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(400, 5, generator=gen)
    w = torch.randn(5, 3, generator=gen)
    y = x @ w + 2.0
    fit = probe.ridge_fit(x[:300], y[:300], alpha=1e-6)
    assert probe.r2(*probe.sse_sst(probe.ridge_predict(fit, x[300:]), y[300:])) > 0.9999


def test_r2_of_a_constant_target_is_nan_and_of_noise_near_zero(probe):
    assert math.isnan(probe.r2(torch.zeros(3), torch.zeros(3)))
    gen = torch.Generator().manual_seed(1)
    x, y = torch.randn(2000, 4, generator=gen), torch.randn(2000, 1, generator=gen)
    fit = probe.ridge_fit(x[:1000], y[:1000])
    assert abs(probe.r2(*probe.sse_sst(probe.ridge_predict(fit, x[1000:]), y[1000:]))) < 0.02


def test_chebyshev_distances_on_a_row_major_grid(probe):
    d = probe.chebyshev((3, 4))
    assert d.shape == (12, 12)
    assert d[0, 0] == 0 and d[0, 5] == 1 and d[0, 11] == 3 and d[4, 3] == 3
    assert torch.equal(d, d.T)


def test_cell_targets_pool_one_channel_row_major(probe):
    bev = torch.zeros(1, 3, 4, 4, dtype=torch.uint8)
    bev[0, 0, 0, 2:] = 255  # top row, right half: half of cell (0, 1) in a 2x2 grid
    assert probe.cell_targets(bev, 0, (2, 2)).tolist() == [[0.0, 0.5, 0.0, 0.0]]
    assert probe.cell_targets(bev, 1, (2, 2)).abs().sum() == 0


def test_locality_finds_tokens_that_carry_only_their_own_cell(probe):
    """Token i holds cell i's value (plus noise features): R^2 ~1 at d = 0 and ~0 beyond."""
    gen = torch.Generator().manual_seed(2)
    grid = (3, 3)
    cells = [torch.rand(600, 9, generator=gen) for _ in range(2)]
    tokens = [torch.cat([c.unsqueeze(-1), torch.randn(600, 9, 3, generator=gen)], dim=-1) for c in cells]
    by_d = probe.locality(tuple(tokens), tuple(cells), probe.chebyshev(grid))
    assert by_d[0] > 0.99
    assert abs(by_d[1]) < 0.05 and abs(by_d[2]) < 0.05


def test_content_compares_one_token_a_random_subset_and_all(probe):
    """A target spread over all tokens' mean is read best from the mean of all of them."""
    gen = torch.Generator().manual_seed(3)
    toks = [torch.randn(800, 10, 2, generator=gen) for _ in range(2)]
    ys = [t.mean(1)[:, :1] for t in toks]
    out = probe.content(tuple(toks), tuple(ys), k=3, draws=4, seed=0)
    assert out["mean of all 10"] > 0.99
    assert out["one token"] < out["mean of 3 random"] < out["mean of all 10"]


def test_beyond_speed_removes_what_speed_explains(probe):
    v = [torch.linspace(0, 20, 100).unsqueeze(1)] * 2
    x = [2.5 * s.expand(100, 10) + 0.01 * s**2 for s in v]
    fit_res, test_res = probe.beyond_speed(tuple(x), tuple(v))
    assert fit_res.abs().max() < 1e-2 and test_res.abs().max() < 1e-2
