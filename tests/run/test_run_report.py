"""report.md from a CSV alone (tests/run/fixtures/results.csv, a labelled fixture of test-double rows)."""

from __future__ import annotations

import shutil
import statistics

import pytest
from runhelpers import HERE, cli, read_csv

from tokenbench.run import paper_tables
from tokenbench.run.plots import current_frame_cells, pareto_front

FIXTURE = HERE / "fixtures" / "results.csv"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("fixture_run")
    shutil.copy(FIXTURE, run_dir / "results.csv")
    assert cli("report", run_dir) == 0
    return run_dir, (run_dir / "report.md").read_text()


def test_every_paper_table_is_mirrored(report):
    _, text = report
    for heading in ("## Table I", "## Table II", "## Table III", "## Table IV", "## Table V",
                    "## Budget sweep", "## Infractions per km", "## Provenance"):
        assert heading in text, heading
    assert paper_tables.SOURCE in text
    assert "| paper DS |" in text and "paper TFLOPs (LLaVA-7B / TinyLLaVA)" in text
    assert "tokenbench run --reducers all,qformer,storm" in text  # the command that produced the numbers
    assert "fixture-not-a-result" in text  # provenance shows the fixture for what it is


def test_table3_entry_is_mean_and_std_over_runs(report):
    _, text = report
    rows = [r for r in read_csv(FIXTURE) if r["reducer"] == "tome" and r["budget"] == "120"
            and r["track"] == "long"]
    ds = [float(r["ds"]) for r in rows]
    assert len(ds) == 3
    expected = f"{statistics.mean(ds):.1f} ± {statistics.stdev(ds):.1f}"
    line = next(line for line in text.splitlines() if line.startswith("| `tome` | 120 |"))
    assert expected in line
    assert "28.4 ± 1.3" in line  # the paper's ToMe DS (Table III) sits beside it


def test_reference_row_stands_in_at_every_budget(report):
    _, text = report
    table1 = text.split("## Table I ")[1].split("## Table II")[0]
    total = {r["visual_tokens"] for r in read_csv(FIXTURE) if r["reducer"] == "all"}
    assert len(total) == 1 and f"| `all` | {total.pop()} |" in table1  # T*N tokens, one budget only


def test_plots_are_written(report):
    run_dir, text = report
    for name in ("pareto.png", "budget_sweep.png"):
        assert (run_dir / "plots" / name).stat().st_size > 1000
        assert f"(plots/{name})" in text


def test_pareto_front_and_token_cells():
    front = pareto_front([(1.0, 10.0), (2.0, 5.0), (2.0, 30.0), (4.0, 20.0), (8.0, 40.0)])
    assert front == [(1.0, 10.0), (2.0, 30.0), (8.0, 40.0)]
    # T=2 frames of a 10x10 grid: indices 100..199 are the current frame
    assert current_frame_cells([5, 100, 123, 199, -1], T=2, N=100, grid=(10, 10)) == [(0, 0), (2, 3), (9, 9)]


def test_bad_csv_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "results.csv").write_text("cell_id,reducer\nx,y\n")
    assert cli("report", tmp_path) == 2
    assert "columns do not match the results schema" in capsys.readouterr().err


def test_replicates_table_is_each_training_and_the_spread_over_them(tmp_path):
    """A second training replicate of the fixture, every DS 10 points higher: each replicate's mean over
    its runs, then their mean ± std (std of m and m + 10: 7.1)."""
    import csv

    rows = read_csv(FIXTURE)
    shifted = [{**r, "cell_id": r["cell_id"] + "/replicate1", "replicate": "1",
                "ds": "" if r["ds"] == "" else repr(float(r["ds"]) + 10)} for r in rows]
    with open(tmp_path / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*rows[0].keys(), "replicate"])
        writer.writeheader()
        writer.writerows([{**r, "replicate": "0"} for r in rows] + shifted)
    assert cli("report", tmp_path) == 0
    text = (tmp_path / "report.md").read_text()
    table = text.split("## Training replicates")[1].split("\n## ")[0]
    tome = [float(r["ds"]) for r in rows if r["reducer"] == "tome" and r["budget"] == "120"
            and r["track"] == "long"]
    m = statistics.mean(tome)
    line = next(x for x in table.splitlines() if x.startswith("| `tome` | long |"))
    spread = statistics.stdev([m, m + 10])
    assert line == f"| `tome` | long | {m:.1f} | {m + 10:.1f} | {m + 5:.1f} ± {spread:.1f} |"
    assert "--replicates 2" in text and "2 training replicates" in text


def test_replicate_gaps_are_taken_within_each_training(tmp_path):
    """Replicate 1 of the fixture: every reduced row 10 DS higher, the all-token row unchanged. The gap to
    all-token is taken within each replicate (g, then g - 10) and summarized over them (g - 5 ± 7.1); a run
    with one replicate, or without a keep-every-token row, has no such table."""
    import csv

    rows = read_csv(FIXTURE)

    def shifted(r):
        ds = r["ds"] if r["ds"] == "" or r["reducer"] == "all" else repr(float(r["ds"]) + 10)
        return {**r, "cell_id": r["cell_id"] + "/replicate1", "replicate": "1", "ds": ds}

    def write(path, table_rows):
        path.mkdir()
        with open(path / "results.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=[*rows[0].keys(), "replicate"])
            writer.writeheader()
            writer.writerows(table_rows)

    write(tmp_path / "two", [{**r, "replicate": "0"} for r in rows] + [shifted(r) for r in rows])
    assert cli("report", tmp_path / "two", "--no-plots") == 0
    text = (tmp_path / "two" / "report.md").read_text()
    table = text.split("DS below `all` within each training")[1].split("\n## ")[0]

    def mean_ds(reducer, budget):
        return statistics.mean(float(r["ds"]) for r in rows if r["reducer"] == reducer
                               and r["budget"] == budget and r["track"] == "long" and r["ds"] != "")

    gap = mean_ds("all", "600") - mean_ds("tome", "120")
    line = next(x for x in table.splitlines() if x.startswith("| `tome` | long |"))
    spread = statistics.stdev([gap, gap - 10])
    assert line == f"| `tome` | long | {gap:.1f} | {gap - 10:.1f} | {gap - 5:.1f} ± {spread:.1f} |"
    assert not any(x.startswith("| `all` |") for x in table.splitlines())

    write(tmp_path / "one", [{**r, "replicate": "0"} for r in rows])
    write(tmp_path / "noref", [{**r, "replicate": "0"} for r in rows if r["reducer"] != "all"]
          + [shifted(r) for r in rows if r["reducer"] != "all"])
    for name in ("one", "noref"):
        assert cli("report", tmp_path / name, "--no-plots") == 0
        assert "within each training" not in (tmp_path / name / "report.md").read_text()


def test_reproduce_command_takes_routes_per_track_from_config_json(tmp_path):
    """Every route ('all') and K routes hash differently: the command names what config.json recorded;
    without config.json it falls back to the cells' route count."""
    import json
    import shutil

    from tokenbench.run.results import RUN_FORMAT

    shutil.copy(FIXTURE, tmp_path / "results.csv")
    routes = {int(r["routes"]) for r in read_csv(FIXTURE) if r["status"] == "ok"}
    assert len(routes) == 1
    assert cli("report", tmp_path, "--no-plots") == 0
    assert f"--routes-per-track {routes.pop()} " in (tmp_path / "report.md").read_text()
    for recorded, flag in ((None, "--routes-per-track all "), (4, "--routes-per-track 4 ")):
        (tmp_path / "config.json").write_text(json.dumps({"format": RUN_FORMAT,
                                                          "config": {"routes_per_track": recorded}}))
        assert cli("report", tmp_path, "--no-plots") == 0
        assert flag in (tmp_path / "report.md").read_text()


def test_replicate_ranks_and_their_agreement(tmp_path):
    """Three replicates of the fixture: replicate 1 a copy, replicate 2 with every DS d turned into
    100 - d (the order reversed). Ranks within each replicate follow the DS means, Spearman's rho is
    1 between equal orders and -1 between reversed ones; a reducer missing from a replicate is not ranked."""
    import csv

    from tokenbench.run import report_replicates, report_stats

    rows = read_csv(FIXTURE)

    def replicate(r, s, flip):
        ds = r["ds"] if r["ds"] == "" or not flip else repr(100 - float(r["ds"]))
        return {**r, "cell_id": r["cell_id"] + f"/replicate{s}", "replicate": str(s), "ds": ds}

    table_rows = ([{**r, "replicate": "0"} for r in rows] + [replicate(r, 1, False) for r in rows]
                  + [replicate(r, 2, True) for r in rows if r["reducer"] != "divprune"])
    with open(tmp_path / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*rows[0].keys(), "replicate"])
        writer.writeheader()
        writer.writerows(table_rows)
    df = report_stats.load_frame(tmp_path / "results.csv")
    ds = report_replicates.replicate_ds(df, 120, "long")
    assert "`divprune`" not in ds.index and {"`all`", "`tome`", "`storm`"} <= set(ds.index)
    n = len(ds)
    means = {rid: statistics.mean(float(r["ds"]) for r in rows if f"`{r['reducer']}`" == rid
                                  and r["track"] == "long" and r["ds"] != ""
                                  and r["budget"] == ("600" if rid == "`all`" else "120"))
             for rid in ds.index}
    best = max(means, key=means.get)
    assert ds.loc[best, 0] == pytest.approx(means[best])
    assert {(a, b): round(rho, 9) for a, b, rho in report_replicates.rank_agreement(ds)} == {
        (0, 1): 1.0, (0, 2): -1.0, (1, 2): -1.0}

    assert cli("report", tmp_path, "--no-plots") == 0
    text = (tmp_path / "report.md").read_text()
    section = text.split("rank in each training")[1].split("\n## ")[0]
    line = next(x for x in section.splitlines() if x.startswith(f"| {best} | long |"))
    assert line.startswith(f"| {best} | long | 1 | 1 | {n} | {(2 + n) / 3:.1f} |")
    assert "on long (" in section and "0–1 1.00, 0–2 -1.00, 1–2 -1.00" in section
    assert f" 0 of {n * (n - 1) // 2} pairs" in section  # reversed in replicate 2: no pair keeps its order


def test_consistent_pairs_counts_orders_kept_in_every_replicate():
    import pandas as pd

    from tokenbench.run.report_replicates import consistent_pairs

    ds = pd.DataFrame({0: [3.0, 2.0, 1.0], 1: [3.0, 1.0, 2.0], 2: [3.0, 2.0, 2.0]})
    # (0, 1) and (0, 2) keep their order; (1, 2) flips in replicate 1 and ties in replicate 2
    assert consistent_pairs(ds) == (2, 3)


def test_reproduce_command_of_an_identity_only_run_names_the_identity_not_every_reducer():
    """Alone, `--reducers all` means every reducer: a run of the identity reducer alone is `all,all`."""
    from tokenbench.run.report import reproduce_command
    from tokenbench.run.report_stats import load_frame

    df = load_frame(FIXTURE)
    assert reproduce_command(df).startswith("tokenbench run --reducers all,")  # the fixture's several ids
    assert reproduce_command(df[df["reducer"] == "all"]).startswith("tokenbench run --reducers all,all ")
