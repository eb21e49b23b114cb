"""`tokenbench cost`: TFLOPs (MACs), peak memory and FPS per reducer and budget; `--paper` for Table I.

    tokenbench cost [--reducers SPEC] [--budget 120 | --budgets 30,60,...] [--profile default]
                    [--threads 1] [--no-fps] [--paired] [--pipeline model|reference] [--json PATH]
    tokenbench cost --paper [--text-tokens 40] [--gpu-results PATH] [--json PATH]

The model is `tokenbench.model.build_mllm(profile, reducer=ID, budget=B)` (`--pipeline model`, the
default); `--pipeline reference` uses tokenbench.cost.reference.ReferenceStep, a small composition of
real parts that is not the driving MLLM. See docs/cost.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tokenbench.errors import UsageError

MIN_ITERS = 10


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "cost", help="TFLOPs, peak memory and FPS per reducer and budget (or --paper: SToRM Table I)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--paper", action="store_true",
                   help="reproduce the cost columns of the paper's Table I at Llama-2-7B / TinyLlama-1.1B")
    p.add_argument("--reducers", default="all", help="reducer spec: 'all' (every reducer), ids, wildcards")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--budget", type=int, default=None, help="visual tokens after reduction")
    group.add_argument("--budgets", default=None, help="comma list of budgets, e.g. 30,60,120")
    p.add_argument("--profile", default="default", help="smoke | default | paper (tokenbench/profiles.py)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for timing (default 1)")
    p.add_argument("--no-fps", action="store_true", help="skip timing (counts and memory only)")
    p.add_argument("--paired", action="store_true",
                   help="also time each row interleaved with the all-token model: speed-up with spread")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up steps (default 3)")
    p.add_argument("--iters", type=int, default=MIN_ITERS, help=f"timed steps, >= {MIN_ITERS} (default 10)")
    p.add_argument("--repeats", type=int, default=3, help="paired-timing repeats (default 3)")
    p.add_argument("--pipeline", choices=("model", "reference"), default="model",
                   help="model: tokenbench.model.build_mllm; "
                        "reference: the cost module's reference composition")
    p.add_argument("--text-tokens", type=int, default=None,
                   help="text tokens of the paper-scale counts (default 40, see docs/cost.md)")
    p.add_argument("--gpu-results", type=Path, default=None,
                   help="--paper: JSON written by scripts/gpu_paper_scale.py, to fill the FPS column")
    p.add_argument("--markdown", action="store_true", help="print markdown tables")
    p.add_argument("--json", type=Path, default=None,
                   help="write results here (atomic; a rerun resumes, other settings are refused)")
    p.set_defaults(func=run)


def _budgets(args: argparse.Namespace, profile: Any) -> list[int]:
    if args.budgets is not None:
        try:
            budgets = [int(b) for b in args.budgets.split(",") if b.strip()]
        except ValueError:
            raise UsageError(f"--budgets must be a comma list of integers, got {args.budgets!r}") from None
        if not budgets:
            raise UsageError("--budgets is empty")
    else:
        budgets = [profile.budget if args.budget is None else args.budget]
    total = profile.frames * profile.tokens_per_frame
    for b in budgets:
        if b < 1:
            raise UsageError(f"budget must be >= 1, got {b}")
        if b > total:
            raise UsageError(f"budget {b} is larger than the {total} visual tokens (T*N = {profile.frames}*"
                             f"{profile.tokens_per_frame}) of profile {profile.name!r}")
    return list(dict.fromkeys(budgets))


def _builder(pipeline: str) -> Callable[[Any, str, int | None], Any]:
    if pipeline == "reference":
        from tokenbench.cost.reference import ReferenceStep

        return lambda profile, rid, budget: ReferenceStep(profile, rid, budget)
    try:
        from tokenbench.model import build_mllm
    except ImportError as err:
        raise UsageError(
            f"tokenbench cost needs tokenbench.model.build_mllm (the driving MLLM), which cannot be imported "
            f"({err}); use --pipeline reference for the cost module's reference composition, or --paper"
        ) from None

    def build(profile: Any, rid: str, budget: int | None) -> Any:
        return build_mllm(profile, reducer=rid, budget=budget).eval()

    return build


def _check_common(args: argparse.Namespace) -> None:
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    if args.iters < MIN_ITERS:
        raise UsageError(f"--iters must be >= {MIN_ITERS} (FPS is a median of at least {MIN_ITERS} steps)")
    if args.warmup < 0 or args.repeats < 1:
        raise UsageError("--warmup must be >= 0 and --repeats >= 1")
    if args.text_tokens is not None and args.text_tokens < 0:
        raise UsageError(f"--text-tokens must be >= 0, got {args.text_tokens}")


def run(args: argparse.Namespace) -> int:
    _check_common(args)
    if args.paper:
        return run_paper(args)
    return run_rows(args)


def run_paper(args: argparse.Namespace) -> int:
    from tokenbench.cost.projection import PAPER_TEXT_TOKENS
    from tokenbench.cost.report import format_paper, our_reducer_dicts, paper_rows, ratio_check_dicts
    from tokenbench.cost.results import ResultsFile

    text = PAPER_TEXT_TOKENS if args.text_tokens is None else args.text_tokens
    gpu = None
    if args.gpu_results is not None:
        try:
            gpu = json.loads(args.gpu_results.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise UsageError(f"--gpu-results {args.gpu_results}: cannot read it ({err})") from None
        if not isinstance(gpu, dict) or gpu.get("kind") != "tokenbench-gpu-paper-scale" or gpu.get("dry_run"):
            raise UsageError(f"--gpu-results {args.gpu_results}: not a GPU measurement of "
                             "scripts/gpu_paper_scale.py (a --dry-run file or another kind of file)")
    results = None
    if args.json is not None:  # checked first: a file with other settings is refused before any work
        settings = {"text_tokens": text, "gpu_results": None if gpu is None else str(args.gpu_results)}
        try:
            results = ResultsFile(args.json, "tokenbench-cost-paper", settings, ("backbone", "method"))
        except ValueError as err:
            raise UsageError(str(err)) from None
    try:
        rows = paper_rows(text, gpu)
        checks = ratio_check_dicts(text)
        ours = our_reducer_dicts(text)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if results is not None:
        if not results.rows:
            results.rows = rows
            results.extra = {"ratio_checks": checks, "with_our_reducers": ours}
            results.save()
    print(f"SToRM Table I cost columns, reproduced (text tokens = {text} for every row)\n")
    print(format_paper(rows, checks, text, markdown=args.markdown, ours=ours))
    return 0


def run_rows(args: argparse.Namespace) -> int:
    import torch

    import reducers
    from tokenbench.cost.projection import PAPER_TEXT_TOKENS
    from tokenbench.cost.report import cost_row, format_cost_rows
    from tokenbench.cost.results import ResultsFile
    from tokenbench.profiles import get_profile

    try:
        profile = get_profile(args.profile)
        ids = reducers.resolve(args.reducers)
    except ValueError as err:
        raise UsageError(str(err)) from None
    budgets = _budgets(args, profile)
    text = PAPER_TEXT_TOKENS if args.text_tokens is None else args.text_tokens
    measure_fps = not args.no_fps
    if args.paired and not measure_fps:
        raise UsageError("--paired times the models; it cannot be combined with --no-fps")
    build = _builder(args.pipeline)
    torch.set_num_threads(args.threads)
    settings = {"profile": profile.name, "profile_hash": profile.config_hash(), "pipeline": args.pipeline,
                "threads": args.threads, "fps": measure_fps, "paired": args.paired, "warmup": args.warmup,
                "iters": args.iters, "repeats": args.repeats, "paper_text_tokens": text}
    try:
        results = ResultsFile(args.json, "tokenbench-cost", settings, ("reducer", "budget"))
    except ValueError as err:
        raise UsageError(str(err)) from None

    jobs = []
    for rid in ids:
        keeps = reducers.get_class(rid).keeps_count
        for budget in budgets if keeps else [None]:
            jobs.append((rid, budget))
    baseline = None
    shown, failed = [], []
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    progress = tqdm(jobs, desc="cost", unit="row", file=sys.stderr, disable=len(jobs) < 2) if tqdm else jobs
    for rid, budget in progress:
        row = results.get(reducer=rid, budget=budget)
        if row is None:
            # the identity (keeps every token) is the paired baseline; every other reducer is timed beside it
            is_identity = not reducers.get_class(rid).keeps_count
            try:
                model = build(profile, rid, budget)
                if args.paired and not is_identity and baseline is None:
                    baseline = build(profile, "all", None)
                row = cost_row(model, reducer=rid, budget=budget, pipeline=args.pipeline,
                               measure_fps=measure_fps, warmup=args.warmup, iters=args.iters,
                               paper_text_tokens=text,
                               baseline=baseline if args.paired and not is_identity else None,
                               repeats=args.repeats, is_baseline=args.paired and is_identity)
            except (ValueError, TypeError) as err:  # e.g. a reducer needing a signal this pipeline lacks
                if len(jobs) == 1:
                    raise UsageError(f"reducer {rid!r} (budget {budget}): {err}") from None
                failed.append(f"{rid} (budget {budget}): {err}")
                continue
            results.add(row)
        shown.append(row)
    if results.resumed:
        print(f"(resumed {results.resumed} finished row(s) from {args.json})", file=sys.stderr)
    print(f"tokenbench cost — profile {profile.name!r}, pipeline {args.pipeline!r}\n")
    if shown:
        print(format_cost_rows(shown, text, markdown=args.markdown))
    if failed:  # not written to the JSON file: a rerun retries them
        print("\nnot measured (error):\n" + "\n".join(f"  {f}" for f in failed), file=sys.stderr)
        return 1
    return 0
