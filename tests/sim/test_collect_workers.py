"""Expert collections in worker processes equal a one-process `collect`, manifest order included."""

import json
from pathlib import Path

import pytest

from tokenbench.sim import dataset
from tokenbench.sim.collect import CollectConfig, collect
from tokenbench.sim.collect_workers import collect_in_workers


def entries(out: Path) -> list[tuple[str, str]]:
    return [(e["id"], e["sha256"]) for e in json.loads((out / "manifest.json").read_text())["episodes"]]


def test_two_worker_collection_equals_one_process_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    config = CollectConfig(track="tiny", seed=100, noise=0.05)
    collect(tmp_path / "one", config, 3, progress=False)
    # a partly finished collection: the worker run resumes it and appends the rest in plan order
    collect(tmp_path / "two", config, 1, progress=False)
    collect_in_workers([(tmp_path / "two", config, 3)], 2, progress=False)
    assert entries(tmp_path / "two") == entries(tmp_path / "one")
    assert len(entries(tmp_path / "one")) == 3
    assert len(dataset.load_episodes(tmp_path / "two", verify=True)) == 3  # files match their sha256
    collect_in_workers([(tmp_path / "two", config, 3)], 2, progress=False)  # finished: nothing to do
    assert entries(tmp_path / "two") == entries(tmp_path / "one")


def test_bad_worker_arguments_are_refused(tmp_path):
    expert = CollectConfig(track="tiny")
    with pytest.raises(ValueError, match="workers must be >= 1"):
        collect_in_workers([(tmp_path / "a", expert, 1)], 0)
    with pytest.raises(ValueError, match="policy_factory"):
        collect_in_workers([(tmp_path / "a", CollectConfig(track="tiny", agent="dagger-x"), 1)], 2)
    with pytest.raises(ValueError, match="policy_factory"):
        collect_in_workers([(tmp_path / "a", expert, 1)], 2, policy_factory=dict)
