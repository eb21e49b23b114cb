"""Paper-scale counts on weight-free (meta) backbones, the Table I reproduction, and their bad inputs."""

from __future__ import annotations

import pytest

from tokenbench.cost.analytic import param_count, prefill_macs
from tokenbench.cost.backbones import get_backbone, llm_params, weight_free_llm
from tokenbench.cost.flops import count_decoder_macs
from tokenbench.cost.paper import TABLE_I, ratio_checks, reproduce_table
from tokenbench.cost.projection import PAPER_TEXT_TOKENS, project_llm_macs, project_memory


def test_weight_free_builds_use_no_memory_and_match_published_sizes() -> None:
    llm = weight_free_llm("llava-1.5-7b")
    assert all(p.device.type == "meta" for p in llm.parameters())
    # Published parameter counts of Llama-2-7B and TinyLlama-1.1B (with lm head)
    assert llm_params("llava-1.5-7b") == 6_738_415_616 == param_count(get_backbone("llava-1.5-7b").shape)
    assert llm_params("tinyllava-1.5b") == 1_100_048_384 == param_count(get_backbone("tinyllava-1.5b").shape)


@pytest.mark.parametrize(("backbone", "seq_len"), [("llava-1.5-7b", 160), ("tinyllava-1.5b", 1840)])
def test_meta_fvcore_count_equals_formula(backbone: str, seq_len: int) -> None:
    shape = get_backbone(backbone).shape
    a = shape.layers * (shape.hidden * (shape.q_dim + 2 * shape.kv_dim) + shape.q_dim * shape.hidden
                        + 3 * shape.hidden * shape.intermediate)
    b = 2 * shape.layers * shape.q_dim
    expected = a * seq_len + b * seq_len**2  # the formula written out, independently of analytic.py
    assert prefill_macs(shape, seq_len) == expected
    counted = project_llm_macs(backbone, seq_len - PAPER_TEXT_TOKENS)  # fvcore on the meta decoder (cached)
    assert counted.macs_fvcore == counted.macs_analytic == expected


def test_meta_count_without_the_cache() -> None:
    small = count_decoder_macs(weight_free_llm("tinyllava-1.5b"), 16, batch=2)
    assert small.total == prefill_macs(get_backbone("tinyllava-1.5b").shape, 16, batch=2)


def test_known_paper_scale_numbers() -> None:
    # Llama-2-7B at 120 + 40 tokens and TinyLlama at 1800 + 40 (MACs, no lm head)
    p7 = project_llm_macs("llava-7b", 120)
    assert (p7.seq_len, p7.macs_fvcore, p7.macs_analytic) == (160, 1_042_871_746_560, 1_042_871_746_560)
    pt = project_llm_macs("tinyllava", 1800, fvcore=False)
    assert pt.macs_fvcore is None
    assert pt.macs_analytic == prefill_macs(get_backbone("tinyllava-1.5b").shape, 1840)


def test_table_one_reproduction_targets() -> None:
    rows = {(r.row.backbone, r.row.method): r for r in reproduce_table(PAPER_TEXT_TOKENS)}
    assert len(rows) == len(TABLE_I) == 6
    targets = [("llava-1.5-7b", "LMDrive (Q-Former)"), ("llava-1.5-7b", "SToRM"), ("tinyllava-1.5b", "SToRM")]
    for key in targets:
        assert abs(rows[key].tflops_error) <= 0.03, (key, rows[key].tflops_error)
        assert rows[key].tmacs_fvcore == rows[key].tmacs_analytic
    for key in [("llava-1.5-7b", "All-token LMDrive"), ("llava-1.5-7b", "SToRM")]:
        assert abs(rows[key].memory_error) <= 0.05  # fp16 weights + KV + fp32 logits vs 16.20 / 14.10 GB
    assert rows[("tinyllava-1.5b", "All-token LMDrive")].tflops_error < -0.15  # not reachable: stated


def test_all_token_rows_are_not_reachable_by_one_prefill() -> None:
    checks = {c.backbone: c for c in ratio_checks()}
    seven = checks["llava-1.5-7b"]
    assert seven.paper_ratio == pytest.approx(30.80 / 1.02)
    assert seven.max_ratio == pytest.approx(27.9, abs=0.05) and not seven.ratio_reachable
    tiny = checks["tinyllava-1.5b"]
    assert tiny.seq_len_for_paper_all > tiny.context == 2048 and not tiny.length_reachable
    shape = get_backbone("tinyllava-1.5b").shape
    need = tiny.seq_len_for_paper_all
    assert prefill_macs(shape, need) >= 2.65e12 > prefill_macs(shape, need - 1)


def test_paper_scale_memory_model() -> None:
    m = project_memory("llava-1.5-7b", 3040)
    assert m.llm_weights == 2 * 6_738_415_616
    assert m.kv_cache == 2 * 32 * 4096 * 3040 * 2  # K and V, 32 layers, fp16
    assert m.logits == 3040 * 32000 * 4  # fp32 logits of every position
    assert m.projector_weights == 2 * (1024 * 4096 + 4096 + 4096 * 4096 + 4096)
    assert m.vision_weights > 0 and m.total == m.weights + m.kv_cache + m.logits


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="unknown backbone 'llama-3-8b'"):
        project_llm_macs("llama-3-8b", 120)
    with pytest.raises(ValueError, match="2048-position context of TinyLlama"):
        project_llm_macs("tinyllava-1.5b", 3000)  # the all-token count of the 7B row
    with pytest.raises(ValueError, match="visual_tokens"):
        project_llm_macs("llava-1.5-7b", -1)
    with pytest.raises(ValueError, match="context"):
        project_memory("tinyllava-1.5b", 2049)


def test_reduced_rows_with_our_reducers_add_their_declared_macs() -> None:
    import reducers
    from tokenbench.cost.paper import with_our_reducers

    for w in with_our_reducers():
        t, n, d = w.geometry
        r = reducers.create(w.reducer, budget=120, dim=d, frames=t, tokens_per_frame=n,
                            text_dim=get_backbone(w.backbone).shape.hidden)
        llm = project_llm_macs(w.backbone, 120).macs_fvcore
        assert w.total_tmacs * 1e12 == pytest.approx(llm + r.macs(t, n, d), rel=1e-12)
