"""`tokenbench train`: train the shared driving MLLM's stages for a profile (only what is missing).

    tokenbench train --profile smoke                      # CI: seconds
    tokenbench train --profile default --out DIR          # rebuild the shipped default weights in DIR
    tokenbench train --profile default --reducers storm,random --budget 120
    tokenbench train --profile default --llm PATH         # a local HF checkpoint, frozen from the start
    tokenbench train --profile default --llm-size large   # the larger proxy LLM
    tokenbench train --profile default --reducers all,storm --replicate 1   # a training replicate

Prints the weights directory and each trained model's open-loop errors (held-out episodes).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tokenbench.errors import UsageError
from tokenbench.profiles import PROTOCOLS


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the driving MLLM (encoder, all-token model, reducers)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--profile", default="default", help="smoke, default or paper (default: default)")
    p.add_argument(
        "--reducers",
        default="all",
        help='reducer spec: "all" (every reducer), or a comma list of ids / wildcards (default: all)',
    )
    p.add_argument(
        "--protocol",
        default="finetune",
        choices=PROTOCOLS,
        help="finetune: train projector + head (+ reducer) per reducer; plug: training-free reducers "
        "on the all-token model (only the base stages are trained)",
    )
    p.add_argument("--budget", type=int, default=None, help="visual-token budget (default: the profile's)")
    p.add_argument("--data", type=Path, default=None, help="episode directory (collected there if empty)")
    p.add_argument(
        "--out", type=Path, default=None, help="weights directory (default: tokenbench.train.weights_dir)"
    )
    p.add_argument("--llm", type=Path, default=None, help="a local Hugging Face causal-LM checkpoint folder")
    p.add_argument("--llm-size", default="base", choices=("base", "large"), help="proxy LLM size")
    p.add_argument("--workers", type=int, default=1,
                   help="processes for the collections (stage 0, DAgger) and stage 3 (default 1)")
    p.add_argument("--replicate", type=int, default=0, metavar="S",
                   help="training replicate S > 0: refit the last DAgger round and stage 3 with seed + S "
                   "beside the recipe's own checkpoints (docs/model.md 'Training replicates'; default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import reducers
    from tokenbench.profiles import get_profile
    from tokenbench.run.validate import resolve_reducers
    from tokenbench.train import CheckpointError, ensure_trained
    from tokenbench.train.checkpoints import adapt_path, all_token_path, behaviour_cloning_path, report_path

    try:
        profile = get_profile(args.profile)
    except ValueError as err:
        raise UsageError(str(err)) from None
    ids = list(resolve_reducers(args.reducers, args.protocol))  # under plug: training-free ones only
    if args.budget is not None and args.budget < 1:
        raise UsageError(f"--budget must be a positive integer, got {args.budget}")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.replicate < 0:
        raise UsageError(f"--replicate must be >= 0 (0 = the recipe's own training), got {args.replicate}")
    if args.llm is not None and not (args.llm / "config.json").is_file():
        raise UsageError(f"--llm {args.llm}: not a Hugging Face checkpoint folder (no config.json)")
    try:
        root = ensure_trained(
            profile,
            ids,
            args.protocol,
            data_dir=args.data,
            weights_dir=args.out,
            progress=not args.no_progress,
            budget=args.budget,
            llm=args.llm,
            llm_size=args.llm_size,
            workers=args.workers,
            replicate=args.replicate,
        )
    except (CheckpointError, FileNotFoundError, ValueError) as err:
        raise UsageError(str(err)) from None
    from tokenbench.model.build import build_mllm

    tag = build_mllm(profile, "all", llm_path=args.llm, llm_size=args.llm_size).llm_tag
    budget = profile.budget if args.budget is None else args.budget
    print(f"weights: {root}")
    s = args.replicate
    rows = [("all (before DAgger)", behaviour_cloning_path(root, tag)), ("all", all_token_path(root, tag, s))]
    if args.protocol == "finetune":
        rows += [(r, adapt_path(root, tag, r, budget, s)) for r in ids if reducers.get_class(r).keeps_count]
    if s:
        print(f"training replicate {s}: the last DAgger round and stage 3 refitted with seed + {s}")
    print(f"{'model':<28} {'l1':>7} {'ade':>7} {'fde':>7}   (open loop, held-out episodes, metres)")
    for name, ckpt in rows:
        rep = report_path(ckpt)
        if rep.exists():
            ol = json.loads(rep.read_text()).get("open_loop", {})
            print(
                f"{name:<28} {ol.get('l1', float('nan')):>7.3f} {ol.get('ade', float('nan')):>7.3f} "
                f"{ol.get('fde', float('nan')):>7.3f}"
            )
    return 0
