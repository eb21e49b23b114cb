"""The real path end to end on the smoke profile: tokenbench.train (smoke weights, trained if missing),
tokenbench.agent, tokenbench.sim, tokenbench.metrics and tokenbench.cost, through `tokenbench run`.

Two runs with the same seed give identical driving metrics (cost columns aside), so does the same grid
on Ray actors, the declared reducer GFLOPs reach the CSV exactly, and the kept-token picture is drawn
from the model.
"""

from __future__ import annotations

import os
import shutil

import pytest
import torch
from runhelpers import SMOKE, cli, driving_view, read_csv

ARGS = [*SMOKE, "--reducers", "all,random,storm", "--budget", "20", "--tracks", "tiny", "--runs", "1",
        "--routes-per-track", "1", "--workers", "0"]


def _real_pieces_missing() -> str:
    try:
        from tokenbench.sim.tracks import load_track

        load_track("tiny")
        import tokenbench.agent  # noqa: F401
        import tokenbench.train  # noqa: F401
    except Exception as err:  # noqa: BLE001 - any missing piece skips, naming it
        return f"the real pieces are not all available yet: {type(err).__name__}: {err}"
    return ""


pytestmark = pytest.mark.skipif(bool(_real_pieces_missing()), reason=_real_pieces_missing() or "ok")


@pytest.fixture(scope="module")
def smoke_home(tmp_path_factory):
    """Smoke weights: reuse TOKENBENCH_HOME when set (a warm cache), else train into a fresh one."""
    return os.environ.get("TOKENBENCH_HOME") or str(tmp_path_factory.mktemp("tokenbench_home"))


@pytest.fixture(scope="module")
def first_run(smoke_home, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("TOKENBENCH_HOME", smoke_home)
    mp.delenv("TOKENBENCH_TEST_EVALUATOR", raising=False)
    out = tmp_path_factory.mktemp("real") / "run"
    rc = cli("run", *ARGS, "--out", out)
    yield rc, out, mp
    mp.undo()


def test_real_smoke_run_end_to_end(first_run):
    rc, out, _ = first_run
    assert rc == 0, (out / "cells.jsonl").read_text() if (out / "cells.jsonl").exists() else "no cells"
    rows = read_csv(out / "results.csv")
    assert [r["reducer"] for r in rows] == ["all", "random", "storm"]
    for r in rows:
        assert r["status"] == "ok" and r["cost_status"] == "ok", r
        assert 0 <= float(r["ds"]) <= 100 and 0 <= float(r["is"]) <= 1
        assert float(r["tflops"]) > 0 and float(r["fps"]) > 0 and int(r["steps"]) > 0
    assert {r["visual_tokens"] for r in rows} == {"200", "20"}  # smoke: T*N = 2*100, budget 20
    assert "Table III" in (out / "report.md").read_text()
    assert (out / "plots" / "kept_tokens.png").exists(), (out / "plots").iterdir()


def test_every_cell_records_the_cpu_that_drove_it(first_run):
    """Closed loops reproduce exactly on one CPU only, so each cell names its worker's (docs/run.md)."""
    from tokenbench.cost.pipeline import cpu_name

    _, out, _ = first_run
    rows = read_csv(out / "results.csv")
    assert {r["cpu"] for r in rows} == {cpu_name()} and cpu_name()
    assert "| cpu |" in (out / "report.md").read_text()  # the report's provenance table


def test_reducer_gflops_in_the_csv_are_the_declared_macs(first_run):
    import reducers
    from tokenbench.profiles import get_profile

    _, out, _ = first_run
    p = get_profile("smoke")
    storm = next(r for r in read_csv(out / "results.csv") if r["reducer"] == "storm")
    storm_reducer = reducers.create("storm", budget=20, dim=p.dim, frames=p.frames,
                                    tokens_per_frame=p.tokens_per_frame, text_dim=p.llm.hidden)
    macs = storm_reducer.macs(p.frames, p.tokens_per_frame, p.dim)
    assert float(storm["reducer_gflops"]) == pytest.approx(macs / 1e9, rel=1e-12)


def _closed_loop_again(out, to):
    """A copy of a finished run without its cell log: rerunning it drives every cell again (the
    measured costs and the kept-token picture are kept, so only the closed loop is repeated)."""
    shutil.copytree(out, to)
    (to / "cells.jsonl").unlink()
    return to


def test_same_seed_gives_identical_driving_metrics(first_run, tmp_path):
    _, out, _ = first_run
    again = _closed_loop_again(out, tmp_path / "again")
    assert cli("run", *ARGS, "--out", again) == 0
    assert driving_view(read_csv(again / "results.csv")) == driving_view(read_csv(out / "results.csv"))


@pytest.mark.ray
def test_ray_executor_gives_the_serial_driving_metrics(first_run, ray_instance, tmp_path):
    _, out, _ = first_run
    on_ray = _closed_loop_again(out, tmp_path / "ray")
    assert cli("run", *ARGS, "--executor", "ray", "--workers", "1", "--out", on_ray) == 0
    assert driving_view(read_csv(on_ray / "results.csv")) == driving_view(read_csv(out / "results.csv"))


def test_real_run_trains_and_drives_a_training_replicate(first_run, smoke_home, tmp_path):
    """--replicates 2 on the real pieces: replicate 1 is trained (its last DAgger round and stage 3,
    beside the recipe's checkpoints) and driven; replicate 0's cells drive as the first run's did."""
    from pathlib import Path

    _, out, _ = first_run
    args = [*SMOKE, "--reducers", "all,random", "--budget", "20", "--tracks", "tiny", "--runs", "1",
            "--routes-per-track", "1", "--workers", "0", "--no-plots"]
    rep = tmp_path / "replicates"
    assert cli("run", *args, "--replicates", "2", "--out", rep) == 0
    rows = read_csv(rep / "results.csv")
    assert [(r["reducer"], r["replicate"]) for r in rows] == [("all", "0"), ("all", "1"),
                                                               ("random", "0"), ("random", "1")]
    assert all(r["status"] == "ok" for r in rows)
    first = {r["cell_id"]: r for r in read_csv(out / "results.csv")}
    for r in rows:
        if r["replicate"] == "0":
            assert (r["ds"], r["rc"], r["is"]) == tuple(first[r["cell_id"]][k] for k in ("ds", "rc", "is"))
    trained = {p.name for p in Path(smoke_home).rglob("*-replicate1.safetensors")}
    assert trained == {"all-token-replicate1.safetensors", "random@20-replicate1.safetensors"}
    assert "## Training replicates" in (rep / "report.md").read_text()


def test_pseudo_label_agreement_reads_a_training_replicates_labels(first_run, smoke_home, load_script,
                                                                   monkeypatch, capsys):
    """scripts/pseudo_label_agreement.py NAME=replicate:S: the labels stage 3 trains SToRM on (the trainer's
    own cache), per replicate; an untrained replicate is refused with the command that trains it."""
    from pathlib import Path

    from tokenbench import train

    monkeypatch.setenv("TOKENBENCH_HOME", smoke_home)
    train.ensure_trained("smoke", ["all"], progress=False, replicate=1)  # a no-op after the test above
    module = load_script("pseudo_label_agreement")
    own, rep1 = module.replicate_labels("smoke", 0), module.replicate_labels("smoke", 1)
    assert own.shape == rep1.shape and own.ndim == 2
    assert torch.allclose(own.sum(1), torch.ones(len(own)), atol=1e-4)
    assert not torch.equal(own, rep1)  # another last fit, other labels
    cached = list((Path(smoke_home) / "data" / "smoke" / "cache").glob("pseudo-labels-*.safetensors"))
    assert len(cached) >= 2
    assert torch.equal(module.replicate_labels("smoke", 1), rep1)  # read back from the cache
    frames = own.shape[1] // 100
    assert module.main(["own=replicate:0", "rep1=replicate:1", "--profile", "smoke", "--budget", "20",
                        "--frames", str(frames)]) == 0
    assert "spearman_median" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--replicate 7"):
        module.replicate_labels("smoke", 7)
    with pytest.raises(SystemExit, match="replicate:S takes S >= 0"):
        module.main(["x=replicate:-1", "--profile", "smoke"])
