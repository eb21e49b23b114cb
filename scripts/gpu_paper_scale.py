#!/usr/bin/env python
"""Prepared GPU measurement at the paper's scale: FPS and peak memory of one prefill (SToRM Table I).

Builds randomly initialised Llama-2-7B (the LLM of LLaVA-1.5-7B) and TinyLlama-1.1B (the LLM of
TinyLLaVA-1.5B) from the published configs in tokenbench/cost/backbones.py, in fp16 with SDPA attention
on one CUDA GPU, together with their vision tower and projector (random, resident only: the paper's
memory column includes the whole MLLM's weights). For each backbone it runs one prefill of
S = visual + text tokens at the paper's all-token count (3000 / 1800) and at 120 visual tokens, with
t = 40 text tokens (tokenbench.cost.projection.PAPER_TEXT_TOKENS), and records:

    fps                       1 / median latency of `llm(input_ids, use_cache=True)` (KV cache built,
                              logits for all positions, as HF does by default), torch.inference_mode,
                              3 warm-up calls, median of 20, torch.cuda.synchronize around each call
    max_memory_allocated_gb   torch.cuda.max_memory_allocated of one such call (weights included), GB = 1e9

beside the paper's numbers (4 / 24-25 FPS and 16.20 / 14.10 GB for 7B; 6 / 34-36 FPS and 3.70 / 3.30 GB
for TinyLLaVA). The paper measured on an RTX 4090 and its FPS covers the whole driving MLLM; this script
times the LLM prefill alone, on whatever GPU runs it (the device name is recorded): an upper bound on
the MLLM's FPS on that GPU, not a like-for-like comparison.

    python scripts/gpu_paper_scale.py --out gpu_paper_scale.json          # on a CUDA machine
    python scripts/gpu_paper_scale.py --dry-run --out /tmp/dry.json       # CPU, tiny configs (tests)
    tokenbench cost --paper --gpu-results gpu_paper_scale.json            # fill Table I's FPS column

The output is written atomically after every measurement; a rerun resumes and never overwrites a
measurement already in the file (a file written in the other mode is refused).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from tokenbench.atomic import atomic_write_json  # noqa: E402
from tokenbench.cost.backbones import BACKBONES, PaperBackbone  # noqa: E402
from tokenbench.cost.memory import peak_tensor_bytes  # noqa: E402
from tokenbench.cost.paper import TABLE_I  # noqa: E402
from tokenbench.cost.projection import PAPER_TEXT_TOKENS  # noqa: E402

# Dry run: the same code path on CPU with the backbones shrunk (shapes only; no meaning in the numbers).
_TINY_LLM = {"hidden_size": 64, "intermediate_size": 172, "num_hidden_layers": 2, "num_attention_heads": 4,
             "vocab_size": 256}
_TINY_VISION = {"hidden": 32, "intermediate": 64, "layers": 1, "heads": 2, "image_size": 28, "patch_size": 14}


def shrink(backbone: PaperBackbone) -> PaperBackbone:
    """The backbone with tiny sizes (keeps its GQA ratio and context), for --dry-run."""
    cfg = dict(backbone.llm_config)
    ratio = cfg["num_attention_heads"] // cfg["num_key_value_heads"]
    cfg.update(_TINY_LLM, num_key_value_heads=max(_TINY_LLM["num_attention_heads"] // ratio, 1))
    vision = dataclasses.replace(backbone.vision, **_TINY_VISION)
    return dataclasses.replace(backbone, llm_config=tuple(cfg.items()), vision=vision)


def plan(dry_run: bool) -> list[tuple[str, int, int]]:
    """(backbone, the paper's visual tokens, visual tokens to run) for every Table I token count."""
    pairs = sorted({(r.backbone, r.visual_tokens) for r in TABLE_I}, key=lambda p: (p[0], -p[1]))
    return [(b, v, max(v // 100, 2) if dry_run else v) for b, v in pairs]


def paper_numbers(backbone: str, visual: int) -> dict[str, Any]:
    rows = [r for r in TABLE_I if r.backbone == backbone and r.visual_tokens == visual]
    return {"paper_fps": [r.fps for r in rows], "paper_memory_gb": sorted({r.memory_gb for r in rows})}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(llm: torch.nn.Module, seq_len: int, device: torch.device, warmup: int, iters: int,
            resident_bytes: int) -> dict[str, Any]:
    ids = torch.randint(0, llm.config.vocab_size, (1, seq_len), device=device)

    def step() -> None:
        with torch.inference_mode():
            llm(input_ids=ids, use_cache=True)
        sync(device)

    for _ in range(warmup):
        step()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter_ns()
        step()
        times.append((time.perf_counter_ns() - t0) / 1e9)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        step()
        peak, method = torch.cuda.max_memory_allocated(device), "torch.cuda.max_memory_allocated"
    else:  # dry run: the CPU analogue (resident weights + profiler tensor peak of the call)
        peak, method = resident_bytes + peak_tensor_bytes(step), "weights + torch.profiler tensor peak"
    median = statistics.median(times)
    return {"fps": 1 / median, "latency_ms": median * 1e3, "latency_min_ms": min(times) * 1e3,
            "iters": iters, "warmup": warmup, "max_memory_allocated_gb": peak / 1e9, "memory_method": method}


def load_existing(path: Path, dry_run: bool) -> dict[str, Any] | None:
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    if bool(data.get("dry_run")) != dry_run:
        sys.exit(f"gpu_paper_scale: {path} was written with dry_run={data.get('dry_run')}; "
                 "choose another --out")
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("gpu_paper_scale.json"))
    parser.add_argument("--dry-run", action="store_true", help="CPU, tiny configs: exercise the code path")
    parser.add_argument("--text-tokens", type=int, default=PAPER_TEXT_TOKENS)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--iters", type=int, default=20)
    args = parser.parse_args(argv)

    if args.dry_run:
        device, dtype, text = torch.device("cpu"), torch.float32, min(args.text_tokens, 4)
        warmup, iters = 1, 2
        torch.set_num_threads(1)
    else:
        if not torch.cuda.is_available():
            sys.exit("gpu_paper_scale: no CUDA device (use --dry-run to exercise the script on CPU)")
        device, dtype, text = torch.device("cuda"), torch.float16, args.text_tokens
        warmup, iters = args.warmup, args.iters

    data = load_existing(args.out, args.dry_run) or {
        "kind": "tokenbench-gpu-paper-scale", "dry_run": args.dry_run,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu (dry run)",
        "dtype": str(dtype).replace("torch.", ""), "attention": "sdpa", "torch": torch.__version__,
        "text_tokens": text, "paper_gpu": "NVIDIA RTX 4090", "results": [],
    }
    done = {(r["backbone"], r["paper_visual_tokens"]) for r in data["results"]}
    todo = [p for p in plan(args.dry_run) if p[:2] not in done]
    for key in dict.fromkeys(p[0] for p in todo):
        backbone = shrink(BACKBONES[key]) if args.dry_run else BACKBONES[key]
        llm = backbone.build_llm(device, dtype=dtype).to(dtype)
        vision = backbone.vision.build(device).to(dtype)  # resident only, as in the paper's memory column
        projector = backbone.build_projector(device).to(dtype)
        weights = sum(p.numel() * p.element_size() for m in (llm, vision, projector) for p in m.parameters())
        for _, paper_visual, visual in (p for p in todo if p[0] == key):
            result = {"backbone": key, "visual_tokens": visual, "paper_visual_tokens": paper_visual,
                      "text_tokens": text, "seq_len": visual + text, "weights_gb": weights / 1e9,
                      **measure(llm, visual + text, device, warmup, iters, weights),
                      **paper_numbers(key, paper_visual)}
            data["results"].append(result)
            atomic_write_json(args.out, data)
            print(f"{key:15s} visual {visual:5d} + text {text}: {result['fps']:8.1f} FPS, "
                  f"peak {result['max_memory_allocated_gb']:.4f} GB ({result['memory_method']}) "
                  f"(paper: {result['paper_fps']} FPS, {result['paper_memory_gb']} GB)")
        del llm, vision, projector
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print(f"wrote {args.out} ({len(data['results'])} measurements, device {data['device']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
