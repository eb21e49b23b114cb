"""The results schema: a run's CSV matches SCHEMA exactly, rows are typed, and docs/run.md renders it."""

from __future__ import annotations

import csv
import json

import pytest
from runhelpers import REPO, SMOKE, cli

from tokenbench.run import results
from tokenbench.run.results import COLUMNS, SCHEMA, SchemaError, make_row, read_results_csv

TYPES = {"str": str, "int": int, "float": float, "bool": bool}
# Columns a finished ("ok") cell always fills.
REQUIRED_OK = ("cell_id", "reducer", "budget", "visual_tokens", "track", "run", "traffic_seed", "routes",
               "ds", "rc", "is", "km_driven", "steps", "status", "attempts", "profile", "protocol", "seed",
               "device", "git_commit", "torch_version", "config_hash", "schema_version")


def test_schema_is_well_formed():
    assert len(COLUMNS) == len(set(COLUMNS))
    for col in SCHEMA:
        assert col.type in TYPES, col
        assert col.description, col
        assert col.name == col.name.strip().lower(), col


def test_csv_of_a_run_matches_the_schema(fake, tmp_path):
    out = tmp_path / "run"
    assert cli("run", *SMOKE, "--reducers", "all,storm", "--budget", "20", "--tracks", "tiny", "--runs", "2",
               "--routes-per-track", "2", "--workers", "0", "--out", out, "--no-plots") == 0
    with open(out / "results.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        raw_rows = list(reader)
    assert tuple(header) == COLUMNS
    assert raw_rows and all(len(r) == len(COLUMNS) for r in raw_rows)
    for raw in raw_rows:
        for col, text in zip(SCHEMA, raw):
            value = results.coerce(text, col.type)
            assert value is None or isinstance(value, TYPES[col.type]), (col.name, text)
    rows = read_results_csv(out / "results.csv")
    for row in rows:
        for name in REQUIRED_OK:
            assert row[name] is not None, name
        assert 0 <= row["ds"] <= 100 and 0 <= row["rc"] <= 100 and 0 <= row["is"] <= 1
        assert isinstance(json.loads(row["other_infractions_per_km"]), dict)
    jsonl = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [list(j) for j in jsonl] == [list(COLUMNS)] * len(rows)


def test_make_row_rejects_unknown_and_mistyped_values():
    with pytest.raises(SchemaError, match="not in SCHEMA"):
        make_row({"cell_id": "x", "dss": 1.0})
    with pytest.raises(SchemaError, match="'routes' \\(int\\)"):
        make_row({"routes": 1.5})
    row = make_row({"ds": "12.5", "git_dirty": "false"})
    assert row["ds"] == 12.5 and row["git_dirty"] is False and row["schema_version"] == results.SCHEMA_VERSION


def test_csv_with_a_missing_column_is_rejected_by_name(tmp_path):
    path = tmp_path / "results.csv"
    path.write_text(",".join(c for c in COLUMNS if c != "ds") + "\n")
    with pytest.raises(SchemaError, match=r"missing \['ds'\]"):
        read_results_csv(path)


def test_csv_written_before_a_column_was_added_reads_with_its_default(tmp_path):
    from tokenbench.run.results import ADDED_COLUMNS

    path = tmp_path / "results.csv"
    old = [c for c in COLUMNS if c not in ADDED_COLUMNS]  # a schema-v1 file: no `replicate`
    path.write_text(",".join(old) + "\n" + ",".join("3" if c == "run" else "" for c in old) + "\n")
    (row,) = read_results_csv(path)
    assert row["replicate"] == 0 and row["cpu"] == "" and row["run"] == 3


def test_docs_render_the_current_schema_and_defaults():
    from tokenbench.run.grid import defaults_markdown

    doc = (REPO / "docs" / "run.md").read_text()
    assert results.schema_markdown() in doc, "docs/run.md is out of date: paste results.schema_markdown()"
    assert defaults_markdown() in doc, "docs/run.md is out of date: paste grid.defaults_markdown()"
