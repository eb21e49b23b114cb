"""scripts/gpu_paper_scale.py in its CPU --dry-run mode: same code path, tiny configs, resumable output."""

from __future__ import annotations

import json
from pathlib import Path


def test_dry_run_writes_every_table_one_measurement(tmp_path: Path, capsys, load_script) -> None:
    script = load_script("gpu_paper_scale")
    out = tmp_path / "gpu.json"
    assert script.main(["--dry-run", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["kind"] == "tokenbench-gpu-paper-scale" and data["dry_run"] is True
    got = {(r["backbone"], r["paper_visual_tokens"]) for r in data["results"]}
    assert got == {("llava-1.5-7b", 3000), ("llava-1.5-7b", 120), ("tinyllava-1.5b", 1800),
                   ("tinyllava-1.5b", 120)}
    for r in data["results"]:
        assert r["fps"] > 0 and r["max_memory_allocated_gb"] > r["weights_gb"] > 0
        assert r["seq_len"] == r["visual_tokens"] + r["text_tokens"]
        assert r["paper_fps"] and r["paper_memory_gb"]
    # a rerun resumes: nothing measured twice, nothing overwritten
    assert script.main(["--dry-run", "--out", str(out)]) == 0
    assert len(json.loads(out.read_text())["results"]) == 4
