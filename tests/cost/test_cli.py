"""`tokenbench cost` through the CLI: the --paper table, cost rows on the reference composition, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tokenbench.cli import main


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exit_:  # UsageError -> parser.exit(2, message)
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


def test_paper_table(capsys, tmp_path: Path) -> None:
    target = tmp_path / "paper.json"
    code, out, _ = run(["cost", "--paper", "--json", str(target)], capsys)
    assert code == 0
    assert "text tokens = 40 for every row" in out
    assert out.count("reproduced (<=3%)") == 3
    assert "not reachable by a single prefill count" in out and "27.9x" in out
    assert "not measured (no GPU)" in out
    data = json.loads(target.read_text())
    assert data["settings"]["text_tokens"] == 40 and len(data["rows"]) == 6
    assert {r["method"] for r in data["rows"]} == {"All-token LMDrive", "LMDrive (Q-Former)", "SToRM"}
    # the same settings again: the finished file is reused, not rewritten
    stamp = target.stat().st_mtime_ns
    assert run(["cost", "--paper", "--json", str(target)], capsys)[0] == 0
    assert target.stat().st_mtime_ns == stamp
    # other settings: refused, nothing overwritten
    code, _, err = run(["cost", "--paper", "--text-tokens", "64", "--json", str(target)], capsys)
    assert code == 2 and "other settings" in err and "text_tokens" in err
    assert json.loads(target.read_text())["settings"]["text_tokens"] == 40


def test_cost_rows_reference_pipeline_and_resume(capsys, tmp_path: Path) -> None:
    target = tmp_path / "cost.json"
    argv = ["cost", "--pipeline", "reference", "--profile", "smoke", "--reducers", "all,random", "--budgets",
            "10,10", "--no-fps", "--json", str(target)]
    code, out, _ = run(argv, capsys)
    assert code == 0, out
    for header in ("LLM GMAC fvcore", "LLM GMAC analytic", "reducer GMAC", "encoder GMAC", "projector GMAC",
                   "total GFLOP (2xMAC)", "LLaVA-7B TMAC", "TinyLLaVA-1.5B TMAC", "peak MB", "FPS"):
        assert header in out
    rows = json.loads(target.read_text())["rows"]
    assert [(r["reducer"], r["budget"]) for r in rows] == [("all", None), ("random", 10)]  # 10,10 -> one row
    assert [r["visual_tokens"] for r in rows] == [200, 10]
    assert all(r["llm_gmacs_fvcore"] == r["llm_gmacs_analytic"] for r in rows)
    assert all(r["fps"] is None and r["peak_memory_mb"] > r["weights_mb"] for r in rows)
    assert rows[1]["llava7b"]["seq_len"] == 10 + 40
    code, _, err = run(argv, capsys)
    assert code == 0 and "resumed 2 finished row(s)" in err


@pytest.mark.parametrize(("argv", "message"), [
    (["--budget", "5000"], "larger than the 200 visual tokens"),
    (["--budgets", "10,x"], "comma list of integers"),
    (["--reducers", "nosuch"], "unknown reducer 'nosuch'"),
    (["--iters", "3"], "--iters must be >= 10"),
    (["--profile", "huge"], "unknown profile 'huge'"),
    (["--paired", "--no-fps"], "cannot be combined"),
])
def test_bad_input_is_a_usage_error(capsys, argv: list[str], message: str) -> None:
    code, _, err = run(["cost", "--pipeline", "reference", "--profile", "smoke", *argv], capsys)
    assert code == 2 and message in err


def test_model_pipeline_uses_build_mllm_or_says_why_not(capsys) -> None:
    try:
        from tokenbench.model import build_mllm  # noqa: F401
    except ImportError:
        code, _, err = run(["cost", "--profile", "smoke", "--reducers", "all", "--no-fps"], capsys)
        assert code == 2 and "tokenbench.model.build_mllm" in err and "--pipeline reference" in err
    else:
        argv = ["cost", "--profile", "smoke", "--reducers", "all,divprune", "--budget", "20", "--no-fps"]
        code, out, _ = run(argv, capsys)
        assert code == 0 and "pipeline 'model'" in out and "divprune" in out


def test_gpu_results_must_be_a_gpu_measurement(capsys, tmp_path: Path) -> None:
    fake = tmp_path / "dry.json"
    fake.write_text(json.dumps({"kind": "tokenbench-gpu-paper-scale", "dry_run": True, "results": []}))
    code, _, err = run(["cost", "--paper", "--gpu-results", str(fake)], capsys)
    assert code == 2 and "not a GPU measurement" in err
