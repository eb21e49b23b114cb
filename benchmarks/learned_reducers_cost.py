"""Cost of the learned reducers (SToRM and variants, Q-Former, HiCom): MACs, parameters, quick latency.

    .venv/bin/python benchmarks/learned_reducers_cost.py sweep [--latency] [--frames 2,4,8,16,30]
        SToRM's four predictor designs over T (Tables IV and VI of the paper): MACs from
        `reducers.storm_predictor.predictor_cost_sweep`, optionally the median 1-thread forward latency.
    .venv/bin/python benchmarks/learned_reducers_cost.py reducers [--profile paper] [--latency]
        Every learned reducer (and the identity `all`, for reference) at a profile's geometry (B=1, budget,
        instruction of `text_tokens` real tokens of the LLM width): analytic MACs, parameters and,
        optionally, median / min latency of `reduce` over interleaved rounds (1 thread, eval,
        inference_mode).

A quick check, not a pytest file: the latency numbers gated by the project are the pytest-benchmark ones
(benchmarks/test_reducers_bench.py). On a shared VM compare latencies only within one run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence

import torch

import reducers
from reducers import Context
from reducers.storm_predictor import predictor_cost_sweep
from tokenbench.profiles import get_profile

LEARNED_IDS = ("qformer", "hicom", "storm", "storm-anchors", "storm-soft", "storm-nowindow",
               "storm-transformer", "storm-transformer-nowindow")


def sweep(args: argparse.Namespace) -> None:
    frames = [int(s) for s in args.frames.split(",") if s.strip()]
    rows = predictor_cost_sweep(frames, args.tokens_per_frame, args.dim, latency=args.latency)
    print(f"SToRM predictors, N={args.tokens_per_frame}, D={args.dim}, batch 1")
    print("| design | T | GMAC | params (M) | latency ms (1 thread, median of 5) |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        lat = "-" if r["latency_ms"] is None else f"{r['latency_ms']:.1f}"
        print(f"| {r['design']} | {r['T']} | {r['gmacs']:.3f} | {int(r['params']) / 1e6:.2f} | {lat} |")


def reducer_costs(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    p = get_profile(args.profile)
    t, n, d, budget = p.frames, p.tokens_per_frame, p.dim, p.budget
    text_dim, text_len = p.llm.hidden, p.text_tokens
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(1, t * n, d, generator=g)
    ctx = Context(T=t, N=n, grid=p.grid, text_embeds=torch.randn(1, text_len, text_dim, generator=g),
                  text_mask=torch.ones(1, text_len, dtype=torch.bool))
    hparams = parse_hparams(args.hparams)
    # The identity `all` first: its time is the floor that the shared input checks of `reduce` cost.
    ids = [i.strip() for i in args.only.split(",")] if args.only else ["all", *LEARNED_IDS]
    rows, timed = [], []
    for rid in ids:
        torch.manual_seed(0)
        r = reducers.create(rid, budget=budget, dim=d, frames=t, tokens_per_frame=n, text_dim=text_dim,
                            **(hparams if rid != "all" else {})).eval()
        macs = r.macs(t, n, d, text_len=text_len) if rid == "qformer" else r.macs(t, n, d)
        params = sum(q.numel() for q in r.parameters())
        rows.append({"id": rid, "macs": macs, "params": params, "times": []})
        if args.latency and macs <= args.latency_max_gmac * 1e9:
            timed.append((r, rows[-1]))
    with torch.inference_mode():
        for r, _ in timed:
            for _ in range(args.warmup):
                r.reduce(tokens, ctx.fresh())
        for _ in range(args.rounds):  # interleaved, so load changes hit every reducer alike
            for r, row in timed:
                start = time.perf_counter_ns()
                r.reduce(tokens, ctx.fresh())
                row["times"].append((time.perf_counter_ns() - start) / 1e6)
    extra = f", hparams {hparams}" if hparams else ""
    print(f"profile {p.name}: B=1, T={t}, N={n}, D={d}, budget {budget}, text {text_len} x {text_dim}{extra}")
    print("| reducer | GMAC | params (M) | median ms | min ms |")
    print("|---|---:|---:|---:|---:|")
    for row in rows:
        med = f"{statistics.median(row['times']):.2f}" if row["times"] else "-"
        low = f"{min(row['times']):.2f}" if row["times"] else "-"
        print(f"| {row['id']} | {row['macs'] / 1e9:.3f} | {row['params'] / 1e6:.2f} | {med} | {low} |")


def parse_hparams(text: str) -> dict[str, int | float | str]:
    """"hidden=256,layers=4" -> {"hidden": 256, "layers": 4} (ints, then floats, else strings)."""
    out: dict[str, int | float | str] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, _, value = item.partition("=")
        for cast in (int, float, str):
            try:
                out[key] = cast(value)
                break
            except ValueError:
                continue
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("sweep", help="SToRM predictor designs over T")
    s.add_argument("--frames", default="2,4,8,16,30", help="comma list of T values")
    s.add_argument("--tokens-per-frame", type=int, default=100)
    s.add_argument("--dim", type=int, default=256)
    s.add_argument("--latency", action="store_true", help="also time one forward (1 thread, median of 5)")
    s.set_defaults(func=sweep)
    r = sub.add_parser("reducers", help="every learned reducer at a profile geometry")
    r.add_argument("--profile", default="paper", help="smoke, default or paper")
    r.add_argument("--latency", action="store_true", help="also time reduce() (1 thread)")
    r.add_argument("--rounds", type=int, default=20)
    r.add_argument("--warmup", type=int, default=3)
    r.add_argument("--only", default="", help="comma list of reducer ids (default: all learned ones)")
    r.add_argument("--hparams", default="", help="k=v,... passed to every reducer built (not to `all`)")
    r.add_argument("--latency-max-gmac", type=float, default=15.0, help="skip timing above this many GMAC")
    r.set_defaults(func=reducer_costs)
    args = parser.parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
