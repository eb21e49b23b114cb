"""scripts/replicate_tiers.py: tier pairs over training replicates, run spread, a replicate vs another run."""

import pytest

from tokenbench.run.report_replicates import replicate_ds
from tokenbench.run.report_stats import load_frame
from tokenbench.run.results import make_row, write_results


@pytest.fixture(scope="module")
def tiers(load_script):
    return load_script("replicate_tiers")


def write_run(directory, ds: dict[str, list[list[float]]]) -> None:
    """results.csv with ds[reducer][replicate][run] on `long`; "all" is the 600-token reference; a key
    "random@60" is random at budget 60."""
    rows = []
    for key, reps in ds.items():
        reducer, _, at = key.partition("@")
        budget = 600 if reducer == "all" else int(at or 120)
        for s, runs in enumerate(reps):
            for r, value in enumerate(runs):
                rows.append(make_row({
                    "cell_id": f"{reducer}@{budget}/long/run{r}/rep{s}", "reducer": reducer,
                    "budget": budget, "visual_tokens": budget, "track": "long", "run": r,
                    "replicate": s, "status": "ok", "ds": value, "rc": value, "is": 1.0,
                }))
    directory.mkdir(parents=True, exist_ok=True)
    write_results(directory, rows)


RUN = {
    "all": [[60, 62, 64], [50, 50, 50], [70, 71, 72]],
    "random": [[40, 40, 40], [45, 30, 60], [30, 31, 32]],
    "storm": [[10, 11, 12], [47, 47, 47], [5, 5, 5]],  # above random in replicate 1 only
    "qformer": [[5, 5, 5], [6, 6, 6], [7, 7, 7]],
}


def test_tier_pairs_name_the_replicates_where_a_pair_flips(tiers, tmp_path):
    write_run(tmp_path / "run", RUN)
    ds = replicate_ds(load_frame(tmp_path / "run" / "results.csv"), 120, "long")
    held, broken = tiers.tier_pairs(ds, ["all", "random"], ["storm", "qformer"])
    assert set(held) == {("all", "storm"), ("all", "qformer"), ("random", "qformer")}
    assert broken == [("random", "storm", [1])]
    with pytest.raises(SystemExit, match="hicom"):
        tiers.tier_pairs(ds, ["all"], ["hicom"])


def test_run_std_counts_every_reducer_and_replicate(tiers, tmp_path):
    write_run(tmp_path / "run", RUN)
    spread = tiers.run_std(load_frame(tmp_path / "run" / "results.csv"), "long", 120)
    assert len(spread) == 12  # the 600-token reference is kept beside the 120-token rows
    std = spread.set_index(["reducer", "replicate"])["std"]
    assert std[("all", 0)] == pytest.approx(2.0)
    assert std[("random", 1)] == pytest.approx(15.0)
    assert int((spread["std"] <= 3).sum()) == 11


def test_versus_compares_one_replicate_with_another_runs_first(tiers, tmp_path):
    write_run(tmp_path / "run", RUN)
    # the other run is a budget sweep: its random @ 60 must not enter the comparison at 120
    write_run(tmp_path / "other", {"all": [[50, 52, 54]], "random": [[40, 40, 40]], "random@60": [[0, 0, 0]]})
    table = tiers.versus(load_frame(tmp_path / "run" / "results.csv"),
                         load_frame(tmp_path / "other" / "results.csv"), "long", 0)
    assert list(table.index) == ["all", "random"]  # only the reducers both drove
    assert table.loc["all", "difference"] == pytest.approx(10.0)
    assert table.loc["random", "mean_other"] == pytest.approx(40.0)
    assert not table.loc["all", "within_larger_std"] and table.loc["random", "within_larger_std"]
