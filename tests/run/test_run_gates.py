"""Exact regression gates on FLOP counts, and the quality gate on the shipped default weights.

FLOP gates are exact integers, re-derived here independently of the code under test:
  * the paper-scale LLM projections that fill `tflops_llava7b` / `tflops_tinyllava` equal the closed-form
    prefill MACs of the published Llama-2-7B and TinyLlama-1.1B configs (docs cost-measurement §2);
  * SToRM's sliding-window predictor is exactly linear in T and the no-window one is not (Table VI).
The quality gate drives a fixed route subset with the shipped default weights and checks each gated
reducer's DS against its band in benchmarks/baseline/quality.json; it is skipped, saying why, until both
exist.
"""

from __future__ import annotations

import json

import pytest
from runhelpers import REPO


def llama_prefill_macs(S: int, h: int, L: int, I: int, heads: int, kv_heads: int) -> int:  # noqa: E741
    """MACs(S) = L * [S*h*(q + 2kv) + S*q*h + 3*S*h*I + 2*S^2*q], no lm head, full square (fvcore)."""
    q, kv = h, h // heads * kv_heads
    return L * (S * h * (q + 2 * kv) + S * q * h + 3 * S * h * I + 2 * S * S * q)


LLAMA2_7B = dict(h=4096, L=32, I=11008, heads=32, kv_heads=32)
TINYLLAMA = dict(h=2048, L=22, I=5632, heads=32, kv_heads=4)


@pytest.mark.parametrize("backbone, config", [("llava-1.5-7b", LLAMA2_7B), ("tinyllava-1.5b", TINYLLAMA)])
@pytest.mark.parametrize("visual", [120, 1000])
def test_projected_llm_macs_are_exact(backbone, config, visual):
    from tokenbench.cost.projection import PAPER_TEXT_TOKENS, project_llm_macs

    projection = project_llm_macs(backbone, visual, fvcore=False)
    assert projection.macs_analytic == llama_prefill_macs(visual + PAPER_TEXT_TOKENS, **config)


def test_paper_anchor_values():
    # docs cost-measurement §3: 120 visual + 40 text tokens give 1.043 T (LLaVA-7B) and 0.157 T (TinyLLaVA)
    assert round(llama_prefill_macs(160, **LLAMA2_7B) / 1e12, 3) == 1.043
    assert round(llama_prefill_macs(160, **TINYLLAMA) / 1e12, 3) == 0.157


def test_window_predictor_is_linear_in_T_and_no_window_is_not():
    from tokenbench.run.plots import predictor_complexity

    Ts = (2, 4, 8, 16, 30)
    macs, _ = predictor_complexity(100, 256, Ts)
    if "storm" not in macs or "storm-nowindow" not in macs:
        pytest.skip("the SToRM predictor variants are not registered")
    window, full = macs["storm"], macs["storm-nowindow"]
    assert all(m * Ts[0] == window[0] * T for m, T in zip(window, Ts)), window  # exactly linear
    assert full[-1] / full[-2] > 1.5 * Ts[-1] / Ts[-2]  # superlinear: (TN)^2 token mixing


QUALITY = REPO / "benchmarks" / "baseline" / "quality.json"


def test_quality_gate_on_shipped_default_weights(tmp_path):
    gate = json.loads(QUALITY.read_text())
    from tokenbench.train.weights_dirs import PACKAGED_WEIGHTS

    weights = PACKAGED_WEIGHTS / "default"
    if not (weights / "encoder.safetensors").exists():
        pytest.skip(f"no shipped default weights in {weights} yet (the quality gate needs them)")
    bands = gate.get("bands") or {}
    if not bands or any(b.get("ds_min") is None for b in bands.values()):
        pytest.skip(f"{QUALITY} has no DS bands yet: fill them from `{gate['command']}`")
    from runhelpers import cli, read_csv

    out = tmp_path / "quality"
    args = gate["command"].split()[2:]  # after "tokenbench run"
    assert cli("run", *args, "--out", out, "--no-plots", "--no-progress") in (0, 1)
    rows = [r for r in read_csv(out / "results.csv") if r["status"] == "ok"]
    assert {r["reducer"] for r in rows} == set(bands), "the quality run did not finish every gated reducer"
    for reducer, band in sorted(bands.items()):
        ds = [float(r["ds"]) for r in rows if r["reducer"] == reducer]
        mean = sum(ds) / len(ds)
        assert band["ds_min"] <= mean <= band["ds_max"], (
            f"{reducer}: DS {mean:.1f} outside the band [{band['ds_min']}, {band['ds_max']}]"
        )
