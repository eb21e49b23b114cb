"""A pilot of a recipe change that needs every stage retrained: the pipeline under a changed recipe.

`scripts/pilot_refit_last_round.py` refits only the last DAgger round and stage 3, which is all a change
of stage 2's or stage 3's recipe needs. A change of an earlier stage (the encoder's pretraining, the
expert data) changes everything after it; this script runs the whole pipeline
(`tokenbench.train.ensure_trained`) under the profile's recipe with `--set` overrides, into its own
weights directory, and drives its models closed loop as `tokenbench drive` does. The overrides enter
the profile's recipe, so every checkpoint's config hash (and the DAgger collections' and feature
caches' keys) differs from the suite's: nothing of the shipped training is mistaken for the pilot's,
and the pilot's checkpoints load only under the same overrides.

    python scripts/pilot_recipe.py train --data DATA --out OUT --set encoder.steps=1600 \\
        [--reducers all,random,qformer,storm] [--workers 2]
    python scripts/pilot_recipe.py drive --data DATA --out OUT --set encoder.steps=1600 \\
        --reducer R --track T --runs 3 --json F

DATA is a stage-0 data folder (`tokenbench train --data DATA`; expert episodes collected there if
empty; the pilot's DAgger rounds are collected into it beside the recipe's). `--set KEY=VALUE` is a
Recipe field (dotted for nested ones, VALUE as JSON), as `pilot_refit_last_round.py` takes it. Driving
rounds the weights through float16 first, as the shipped weights are stored (tokenbench.train.ship),
so the pilot drives as shipped weights trained the same way would; `--json` resumes and never
overwrites a finished record (tokenbench.sim.evaluate).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.agent import ModelPolicy  # noqa: E402
from tokenbench.profiles import Profile, get_profile  # noqa: E402
from tokenbench.sim.evaluate import evaluate  # noqa: E402
from tokenbench.train import CheckpointError, ensure_trained  # noqa: E402
from tokenbench.train.loading import load_mllm  # noqa: E402
from tokenbench.train.recipe import Recipe, parse_overrides, with_overrides  # noqa: E402
from tokenbench.train.ship import as_shipped  # noqa: E402

PILOT_KEY = "pilot_recipe"  # in the drive records' agent config, with the overrides


def pilot_profile(name: str, items: list[str]) -> tuple[Profile, dict[str, Any]]:
    """The profile `name` with the `--set` items merged into its recipe; (profile, overrides).
    Refuses no override, an unknown field and an override that leaves the recipe as it is."""
    try:
        base = get_profile(name)
        overrides = parse_overrides(items)
    except ValueError as err:
        raise SystemExit(f"--set: {err}") from None
    if not overrides:
        raise SystemExit("give at least one --set KEY=VALUE (without one the pilot is the suite's recipe)")
    try:
        profile = with_overrides(base, overrides)
    except (ValueError, TypeError) as err:
        raise SystemExit(f"--set: {err}") from None
    if Recipe.for_profile(profile) == Recipe.for_profile(base):
        raise SystemExit(f"--set {' '.join(items)} leaves profile {name!r}'s recipe as it is")
    return profile, overrides


def train(args: argparse.Namespace, profile: Profile) -> int:
    ids = [r for r in args.reducers.split(",") if r]
    if not ids:
        raise SystemExit("--reducers names no reducer")
    start = time.perf_counter()
    root = ensure_trained(profile, ids, "finetune", data_dir=args.data.resolve(), weights_dir=args.out,
                          progress=not args.no_progress, budget=args.budget, workers=args.workers)
    print(f"pilot recipe trained ({', '.join(ids)}) into {root} in {time.perf_counter() - start:.0f} s")
    return 0


def drive(args: argparse.Namespace, profile: Profile, overrides: dict[str, Any]) -> int:
    if args.reducer is None or args.track is None:
        raise SystemExit("drive needs --reducer and --track")
    torch.set_num_threads(1)
    try:
        model = load_mllm(profile, args.reducer, args.budget, weights=args.out)
    except (CheckpointError, ValueError, FileNotFoundError) as err:  # a missing or foreign checkpoint
        raise SystemExit(f"cannot load the pilot's {args.reducer} model from {args.out}: {err}") from None
    # as shipped (float16-rounded) unless --float32 asks for the weights as trained (a diagnostic)
    policy = ModelPolicy((model if args.float32 else as_shipped(model)).eval(), seed=0)
    routes = [r for r in args.routes.split(",") if r] if args.routes else None
    agent_config = {PILOT_KEY: overrides, "weights": str(args.out)}
    if args.float32:  # only then: the float16 records keep the config they were begun with
        agent_config["float16_rounded"] = False
    _, summary = evaluate(args.track, policy, runs=args.runs, route_ids=routes, results_path=args.json,
                          progress=not args.no_progress, agent_config=agent_config)
    ds = summary["ds"]
    print(f"{policy.name} (pilot recipe {overrides}) {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("train", "drive"))
    ap.add_argument("--profile", default="default")
    ap.add_argument("--data", type=Path, required=True, help="a stage-0 data folder")
    ap.add_argument("--out", type=Path, required=True, help="the pilot's weights directory")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a recipe override (repeatable), e.g. encoder.steps=1600")
    ap.add_argument("--reducers", default="all,random", help="train: reducers to train (comma list)")
    ap.add_argument("--budget", type=int, default=None, help="visual-token budget (default: the profile's)")
    ap.add_argument("--workers", type=int, default=1, help="train: processes for collections and stage 3")
    ap.add_argument("--reducer", default=None, help="drive: the reducer")
    ap.add_argument("--track", default=None, help="drive: tiny, short or long")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--routes", default=None, help="drive: comma-separated route ids (default: all)")
    ap.add_argument("--json", type=Path, default=None, help="drive: the record (resumes, never overwritten)")
    ap.add_argument("--float32", action="store_true",
                    help="drive: the weights as trained, not float16-rounded as shipped (a diagnostic)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    profile, overrides = pilot_profile(args.profile, args.overrides)
    if args.command == "train":
        return train(args, profile)
    return drive(args, profile, overrides)


if __name__ == "__main__":
    raise SystemExit(main())
