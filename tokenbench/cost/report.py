"""The rows `tokenbench cost` prints: one per (reducer, budget), with named columns and provenance.

Row (a JSON-ready dict): visual tokens to the LLM, text tokens, LLM GMACs (fvcore and analytic), the
reducer's declared GMACs, encoder / projector / head GMACs, the total and 2 x MAC, the LLM cost projected
at LLaVA-1.5-7B and TinyLLaVA-1.5B for the same visual-token count (`tokenbench.cost.projection`, with
the paper text length), the measured peak memory (and the analytic estimate), FPS, and optionally the
end-to-end speed-up against the all-token model timed interleaved in the same process.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from .backbones import get_backbone
from .paper import TOLERANCE, ratio_checks, reproduce_table, with_our_reducers
from .pipeline import step_callable, step_cost
from .projection import project_llm_macs
from .table import markdown_table, text_table
from .timing import paired_timing

G, T, MB = 1e9, 1e12, 1e6


def _projection(backbone: str, visual: int, text: int) -> dict[str, Any]:
    try:
        p = project_llm_macs(backbone, visual, text)
    except ValueError as err:  # e.g. beyond TinyLlama's 2048-token context
        return {"tmacs": None, "tmacs_analytic": None, "seq_len": visual + text, "note": str(err)}
    return {"tmacs": p.macs_fvcore / T, "tmacs_analytic": p.macs_analytic / T, "seq_len": p.seq_len,
            "note": ""}


def cost_row(model: nn.Module, *, reducer: str, budget: int | None, pipeline: str, measure_fps: bool,
             warmup: int, iters: int, paper_text_tokens: int, baseline: nn.Module | None = None,
             repeats: int = 3, is_baseline: bool = False) -> dict[str, Any]:
    """Count, measure and (optionally) time one model; pair it with `baseline` for a speed-up
    (`is_baseline`: this row is the all-token reference of a paired run)."""
    cost = step_cost(model, measure_fps=measure_fps, warmup=warmup, iters=iters)
    c = cost.count
    row: dict[str, Any] = {
        "reducer": reducer, "budget": budget, "pipeline": pipeline,
        "visual_tokens": c.visual_tokens, "text_tokens": c.text_tokens, "seq_len": c.seq_len,
        "llm_gmacs_fvcore": c.llm / G, "llm_gmacs_analytic": c.llm_analytic / G,
        "reducer_gmacs": c.reducer / G,
        "reducer_gmacs_traced": None if c.reducer_traced is None else c.reducer_traced / G,
        "encoder_gmacs": c.encoder / G, "projector_gmacs": c.projector / G, "head_gmacs": c.head / G,
        "other_gmacs": c.other / G, "lm_head_gmacs_excluded": c.lm_head / G,
        "total_gmacs": c.total / G, "total_gflops_2x": 2 * c.total / G,
        "count_method": c.count_method, "uncounted_ops": c.uncounted_ops,
        "llava7b": _projection("llava-1.5-7b", c.visual_tokens, paper_text_tokens),
        "tinyllava": _projection("tinyllava-1.5b", c.visual_tokens, paper_text_tokens),
        "peak_memory_mb": None if cost.memory is None else cost.memory.peak / MB,
        "peak_memory_method": None if cost.memory is None else cost.memory.method,
        "weights_mb": cost.memory_estimate.weights / MB,
        "memory_estimate_mb": cost.memory_estimate.total / MB,
        "fps": None if cost.timing is None else cost.timing.fps,
        "latency_ms": None if cost.timing is None else cost.timing.median * 1e3,
        "latency_iqr_ms": None if cost.timing is None else [x * 1e3 for x in cost.timing.iqr],
        "speedup_vs_all": "reference" if is_baseline else None,
        "provenance": cost.provenance,
    }
    if baseline is not None:
        paired = paired_timing(step_callable(baseline), step_callable(model), warmup=warmup, iters=iters,
                               repeats=repeats)
        row["speedup_vs_all"] = {"ratio": paired.ratio, "min": paired.spread[0], "max": paired.spread[1],
                                 "ratios": list(paired.ratios), "repeats": repeats, "iters": iters}
    return row


def _num(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    return f"{x:.{digits}f}"


def _gmac(x: float) -> str:
    return f"{x:.4f}" if x < 1 else f"{x:.3f}"


COST_HEADERS = (
    "reducer", "budget", "visual", "text", "LLM GMAC fvcore", "LLM GMAC analytic", "reducer GMAC",
    "encoder GMAC", "projector GMAC", "head GMAC", "total GMAC", "total GFLOP (2xMAC)",
    "LLaVA-7B TMAC", "TinyLLaVA-1.5B TMAC", "peak MB", "est. MB", "FPS", "speed-up vs all", "provenance",
)


def _provenance_cell(row: dict[str, Any]) -> str:
    p = row["provenance"]
    timed = f"{p['threads']}thr" if p.get("timed") else "untimed"
    return f"{row['pipeline']}/{p['device']}/{p['dtype']}/{p['attention']}/{timed}"


def _speedup_cell(row: dict[str, Any]) -> str:
    s = row.get("speedup_vs_all")
    if s is None:
        return "-"
    if s == "reference":
        return "1 (ref)"
    return f"{s['ratio']:.2f}x [{s['min']:.2f}-{s['max']:.2f}]"


def cost_cells(row: dict[str, Any]) -> list[str]:
    tiny = row["tinyllava"]
    return [
        row["reducer"], "-" if row["budget"] is None else str(row["budget"]),
        str(row["visual_tokens"]), str(row["text_tokens"]),
        _gmac(row["llm_gmacs_fvcore"]), _gmac(row["llm_gmacs_analytic"]), _gmac(row["reducer_gmacs"]),
        _gmac(row["encoder_gmacs"]), _gmac(row["projector_gmacs"]), _gmac(row["head_gmacs"]),
        _gmac(row["total_gmacs"]), _gmac(row["total_gflops_2x"]),
        _num(row["llava7b"]["tmacs"]),
        _num(tiny["tmacs"]) if tiny["tmacs"] is not None
        else f"n/a (S={tiny['seq_len']}>{get_backbone('tinyllava-1.5b').max_positions})",
        _num(row["peak_memory_mb"], 1), _num(row["memory_estimate_mb"], 1), _num(row["fps"], 1),
        _speedup_cell(row), _provenance_cell(row),
    ]


def format_cost_rows(rows: list[dict[str, Any]], paper_text_tokens: int, markdown: bool = False) -> str:
    table = (markdown_table if markdown else text_table)(COST_HEADERS, [cost_cells(r) for r in rows])
    notes = [
        "MACs of one end-to-end step (fvcore convention: 1 fused multiply-add = 1; LLM without lm head, full "
        "S x S attention, S = visual + text); 'total' = encoder + reducer macs() + projector + LLM + head "
        "(+ any traced glue).",
        f"LLaVA-7B / TinyLLaVA-1.5B: the LLM prefill of the same visual tokens + {paper_text_tokens} text "
        "tokens at Llama-2-7B / TinyLlama-1.1B, weight-free (fvcore on meta = analytic).",
        "peak MB: weights + torch.profiler tensor peak of one step (CPU) or cuda.max_memory_allocated; "
        "est. MB: weights + KV cache + largest LLM transient.",
        "FPS: 1 / median of the timed steps after warm-up (inference_mode); speed-up vs all: median(all) / "
        "median(this), timed interleaved in one process, median [min-max] over repeats.",
    ]
    if any(r["pipeline"] == "reference" for r in rows):
        notes.append("pipeline 'reference' = tokenbench.cost.reference.ReferenceStep, a small composition "
                     "of real parts (NOT the tokenbench driving MLLM).")
    return table + "\n\n" + "\n".join(f"* {n}" for n in notes)


# ---------------------------------------------------------------- the paper table
PAPER_HEADERS = (
    "backbone", "row", "visual", "text", "S", "paper TFLOPs", "paper LLM part", "ours TMAC fvcore",
    "ours TMAC analytic", "err", "ours 2xMAC", "paper GB", "ours GB (analytic)", "err GB", "paper FPS",
    "ours FPS", "status",
)


def paper_rows(text_tokens: int, gpu_results: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    return [r.to_dict() for r in reproduce_table(text_tokens, gpu_results)]


def paper_cells(d: dict[str, Any]) -> list[str]:
    if d["gpu_fps"] is None:
        fps = "not measured (no GPU)"
    else:
        fps = f"{d['gpu_fps']:.1f} FPS, {d['gpu_memory_gb']:.2f} GB ({d['gpu_device']})"
    return [
        d["backbone"], d["method"], str(d["visual_tokens"]), str(d["text_tokens"]), str(d["seq_len"]),
        f"{d['paper_tflops']:.2f}", f"{d['paper_llm_tflops']:.4f}", f"{d['ours_tmacs_fvcore']:.4f}",
        f"{d['ours_tmacs_analytic']:.4f}", f"{d['tflops_error']:+.1%}", f"{d['ours_2x_mac_tflops']:.3f}",
        f"{d['paper_memory_gb']:.2f}", f"{d['ours_memory_gb']:.2f}", f"{d['memory_error']:+.1%}",
        f"{d['paper_fps']:g}", fps, d["status"],
    ]


def ratio_check_dicts(text_tokens: int) -> list[dict[str, Any]]:
    out = []
    for c in ratio_checks(text_tokens):
        out.append({**c.__dict__, "ratio_reachable": c.ratio_reachable,
                    "length_reachable": c.length_reachable})
    return out


def our_reducer_dicts(text_tokens: int) -> list[dict[str, Any]]:
    return [{**w.__dict__, "error": w.error} for w in with_our_reducers(text_tokens)]


def format_paper(rows: list[dict[str, Any]], checks: list[dict[str, Any]], text_tokens: int,
                 markdown: bool = False, ours: list[dict[str, Any]] | None = None) -> str:
    table = (markdown_table if markdown else text_table)(PAPER_HEADERS, [paper_cells(r) for r in rows])
    lines = [
        "Convention: MACs (1 FMA = 1, the paper's 'TFLOPs' fit this), one prefill, LLM only without "
        f"lm head, full S x S attention, S = visual + {text_tokens} text tokens (the same count for every "
        "row).",
        "'paper LLM part' = the printed value minus the module cost the paper states is inside it (SToRM: "
        "2.1 GFLOPs predictor, Table IV); the Q-Former rows include an unstated Q-Former cost.",
        f"err = ours fvcore / paper LLM part - 1; the target for the 120-token rows is {TOLERANCE:.0%}.",
        "Memory: fp16 weights (LLM + vision tower + projector) + fp16 KV cache of S + fp32 logits of all S "
        "positions; GB = 1e9 bytes.",
    ]
    for c in checks:
        name = "Llama-2-7B" if c["backbone"].startswith("llava") else "TinyLlama-1.1B"
        verdict = []
        if not c["ratio_reachable"]:
            verdict.append(f"the paper's ratio {c['paper_ratio']:.1f}x exceeds the {c['max_ratio']:.1f}x "
                           f"that F({c['all_tokens']}+t)/F({c['reduced_tokens']}+t) reaches at its maximum "
                           "(t=0)")
        else:
            verdict.append(f"the ratio {c['paper_ratio']:.1f}x is below the maximum "
                           f"{c['max_ratio']:.1f}x (t=0), but at t={c['text_tokens']} it is "
                           f"{c['ratio_at_text']:.1f}x")
        need = c["seq_len_for_paper_all"]
        where = "beyond" if need > c["context"] else "within"
        verdict.append(f"matching the all-token row needs S = {need} ({where} the {c['context']}-token "
                       f"context), not {c['all_tokens']}+t")
        lines.append(f"All-token row, {name}: not reachable by a single prefill count: "
                     + "; ".join(verdict) + ".")
    for w in ours or []:
        t, n, d = w["geometry"]
        lines.append(f"With our `{w['reducer']}` reducer's own macs() at T={t}, N={n}, D={d} "
                     f"({w['reducer_gmacs']:.2f} GMAC) instead of the paper's accounting: {w['backbone']} "
                     f"{w['method']} = {w['total_tmacs']:.4f} T vs {w['paper_tflops']:.2f} "
                     f"({w['error']:+.1%}).")
    lines.append("FPS: paper measured on an RTX 4090; ours only from scripts/gpu_paper_scale.py results "
                 "(--gpu-results), otherwise not measured (no GPU was available).")
    return table + "\n\n" + "\n".join(f"* {n}" for n in lines)

