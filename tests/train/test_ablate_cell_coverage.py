"""scripts/ablate_cell_coverage.py: the cell rules of the selection ablation and their reducer."""

import pytest
import torch

from reducers import Context
from reducers.api import frame_budgets


@pytest.fixture(scope="module")
def ablate(load_script):
    return load_script("ablate_cell_coverage")


def cells_per_frame(index: torch.Tensor, T: int, N: int) -> list[set[int]]:
    return [{int(i) % N for i in index if int(i) // N == t} for t in range(T)]


def test_same_cells_keeps_one_set_of_cells_in_every_frame(ablate):
    keys = torch.rand(3, 100, generator=torch.Generator().manual_seed(0))
    index = ablate.same_cells_index(keys, frame_budgets(120, 6))
    assert index.shape == (3, 120)
    for b in range(3):
        frames = cells_per_frame(index[b], 6, 100)
        assert all(len(f) == 20 for f in frames) and all(f == frames[0] for f in frames)
        assert frames[0] == set(keys[b].topk(20).indices.tolist())
        assert torch.equal(index[b], index[b].sort().values)


def test_all_cells_covers_every_cell_newest_frame_first(ablate):
    keys = torch.rand(2, 100, generator=torch.Generator().manual_seed(1))
    index = ablate.all_cells_index(keys, frame_budgets(120, 6))
    assert index.shape == (2, 120)
    for b in range(2):
        frames = cells_per_frame(index[b], 6, 100)
        assert all(len(f) == 20 for f in frames)
        assert set().union(*frames) == set(range(100))
        assert frames[5] == set(keys[b].topk(20).indices.tolist())  # the newest frame gets the first block
        assert frames[0] == frames[5]  # the sixth block wraps to the first
        assert all(not (frames[s] & frames[t]) for s in range(1, 6) for t in range(1, 6) if s != t)
        assert torch.equal(index[b], index[b].sort().values)


def test_all_cells_with_an_uneven_budget_keeps_the_counts(ablate):
    counts = frame_budgets(125, 6)  # the remainder to the newest frames
    index = ablate.all_cells_index(torch.rand(1, 100), counts)
    assert [len(f) for f in cells_per_frame(index[0], 6, 100)] == counts


def test_variants_return_the_budget_with_their_sources(ablate):
    like = ablate.RandomSelect(120, dim=8, frames=6, tokens_per_frame=100)
    tokens = torch.randn(2, 600, 8)
    for variant in ablate.VARIANTS:
        red = ablate.make_variant(variant, like)
        ctx = Context(T=6, N=100, generator=torch.Generator().manual_seed(2))
        out = red.reduce(tokens, ctx)
        assert out.shape == (2, 120, 8)
        gathered = tokens.gather(1, ctx.source_index.unsqueeze(-1).expand(-1, -1, 8))
        assert torch.equal(out, gathered)
    with pytest.raises(ValueError, match="generator"):
        ablate.make_variant("same-cells", like).reduce(tokens, Context(T=6, N=100))
    with pytest.raises(SystemExit, match="unknown variant"):
        ablate.make_variant("nearby", like)
