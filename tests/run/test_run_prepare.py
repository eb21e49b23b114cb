"""The real evaluator's prepare step: what it asks tokenbench.train to train, and with how many processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from tokenbench.run.driver import Execution, training_workers
from tokenbench.run.evaluate import TokenbenchEvaluator
from tokenbench.run.grid import RunConfig


@pytest.mark.parametrize(("execution", "expected"), [
    (Execution(executor="local", workers=2), 2),
    (Execution(executor="local", workers=0), 1),  # cells in the driver: training still gets a process
    (Execution(executor="ray", workers=8), 1),  # Ray actors may be other machines' cores
])
def test_training_gets_the_local_workers(execution, expected):
    assert training_workers(execution) == expected


def test_prepare_trains_every_budget_and_replicate_with_the_given_workers(monkeypatch, tmp_path):
    from tokenbench import train

    calls = []

    def fake_ensure_trained(profile, reducers, protocol, **kwargs):
        calls.append((tuple(reducers), kwargs.get("budget"), kwargs["replicate"], kwargs["workers"]))
        return tmp_path

    monkeypatch.setattr(train, "ensure_trained", fake_ensure_trained)
    config = RunConfig(reducers=("all", "random"), budgets=(60, 120), tracks=("tiny",), runs=1, seed=0,
                       profile="default", protocol="finetune", device="cpu", routes_per_track=None,
                       cost_threads=1, evaluator="tokenbench", total_tokens=600,
                       keeps_all={"all": True, "random": False}, replicates=2)
    runtime = TokenbenchEvaluator(config).prepare(progress=False, workers=2)
    assert calls == [(("random",), 60, 0, 2), (("random",), 120, 0, 2), (("all",), None, 0, 2),
                     (("random",), 60, 1, 2), (("random",), 120, 1, 2), (("all",), None, 1, 2)]
    assert Path(runtime["weights"]) == tmp_path
    calls.clear()
    TokenbenchEvaluator(config).prepare(progress=False)  # the protocol's default: one process
    assert {c[3] for c in calls} == {1}


def test_prepare_trains_a_replicate_only_for_its_cells_still_to_drive(monkeypatch, tmp_path):
    """Growing a run by replicate 2 (or resuming one whose replicate-1 cells are done) trains replicate 2
    only; the recipe's own weights are always ensured (a no-op when shipped)."""
    from tokenbench import train

    calls = []

    def fake_ensure_trained(profile, reducers, protocol, **kwargs):
        calls.append((tuple(reducers), kwargs.get("budget"), kwargs["replicate"]))
        return tmp_path

    monkeypatch.setattr(train, "ensure_trained", fake_ensure_trained)
    config = RunConfig(reducers=("all", "random", "storm"), budgets=(60, 120), tracks=("tiny",), runs=1,
                       seed=0, profile="default", protocol="finetune", device="cpu", routes_per_track=None,
                       cost_threads=1, evaluator="tokenbench", total_tokens=600,
                       keeps_all={"all": True, "random": False, "storm": False}, replicates=3)
    pending = [c for c in config.cells() if c.replicate == 2 and (c.reducer, c.budget) != ("storm", 60)]
    TokenbenchEvaluator(config).prepare(progress=False, cells=pending)
    assert calls == [(("random", "storm"), 60, 0), (("random", "storm"), 120, 0), (("all",), None, 0),
                     (("random",), 60, 2), (("random", "storm"), 120, 2), (("all",), None, 2)]
    calls.clear()
    TokenbenchEvaluator(config).prepare(progress=False, cells=[])  # every cell done
    assert calls == [(("random", "storm"), 60, 0), (("random", "storm"), 120, 0), (("all",), None, 0)]
