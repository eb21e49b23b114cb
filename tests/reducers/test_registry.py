"""The registry API: available, create, resolve, register, unknown ids."""

import pytest
import torch

import reducers
from reducers.api import Context, Reducer, frame_budgets


def test_available_is_sorted_and_contains_identity():
    ids = reducers.available()
    assert ids == sorted(ids)
    assert "all" in ids


def test_spec_for_is_the_inverse_of_resolve():
    for ids in (reducers.available(), ["all"], ["all", "random"], ["storm", "all"], ["tome"]):
        spec = reducers.spec_for(ids)
        resolved = reducers.resolve(spec)
        assert (set(resolved) == set(ids)) if spec == "all" else resolved == ids
    assert reducers.spec_for(["all"]) == "all,all"  # alone, "all" is every reducer
    with pytest.raises(ValueError, match="no reducer ids"):
        reducers.spec_for([])


def test_resolve_all_and_lists():
    assert reducers.resolve("all") == reducers.available()
    assert reducers.resolve("*") == reducers.available()
    assert reducers.resolve("all,all") == ["all"]


def test_unknown_id_suggests_close_ids():
    with pytest.raises(ValueError, match="did you mean 'all'"):
        reducers.create("alll")
    with pytest.raises(ValueError, match="matches no id"):
        reducers.resolve("nothing*")


def test_register_rejects_bad_ids_and_duplicates():
    with pytest.raises(ValueError):
        reducers.register("a,b")

    class Dup(Reducer):
        pass

    with pytest.raises(ValueError, match="already registered"):
        reducers.register("all")(Dup)


def test_frame_budgets_sum_exactly_and_favour_recent_frames():
    assert frame_budgets(120, 30) == [4] * 30
    fb = frame_budgets(121, 30)
    assert sum(fb) == 121 and fb[-1] == 5 and fb[0] == 4
    assert sum(frame_budgets(7, 30)) == 7


def test_context_grid_must_match_n():
    with pytest.raises(ValueError, match="grid"):
        Context(T=2, N=100, grid=(9, 10))
    assert Context(T=2, N=100).grid == (10, 10)


def test_identity_returns_every_token():
    x = torch.randn(2, 3000, 256)
    out = reducers.create("all", budget=120).reduce(x, Context(T=30, N=100))
    assert torch.equal(out, x)
