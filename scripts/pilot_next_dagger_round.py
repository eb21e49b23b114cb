"""Pilot: one more DAgger round on top of a trained model, through the pipeline itself.

The default profile runs R = `Recipe.dagger.rounds` DAgger rounds. This pilot trains round R + 1
exactly as `tokenbench train` would with `rounds = R + 1` (a round's config hash chains on the round
before it and not on R, so rounds 1..R and their DAgger episodes are reused as they are), and drives
the resulting all-token model closed loop. No reducer is involved.

    python scripts/pilot_next_dagger_round.py train --weights SRC --data DATA --out OUT [--workers 2]
    python scripts/pilot_next_dagger_round.py drive --out OUT --data DATA --track long [--runs 3] --json F

`train` copies SRC (a `tokenbench train --profile default` output whose all-token model is round R)
into OUT with the final model moved to the round-R file, the layout an (R + 1)-round run keeps; then the
pipeline collects round R + 1 (the round-R model drives 48 episodes per track, the expert labels; into
DATA/dagger-<hash>/) and fits it (going on from round R's weights over expert + all rounds). Both
resume. `drive` evaluates OUT's all-token model (the record of `tokenbench drive --json`, resumable).
SRC itself is never written.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import time
from pathlib import Path

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.agent import ModelPolicy  # noqa: E402
from tokenbench.profiles import Profile, get_profile  # noqa: E402
from tokenbench.sim.evaluate import evaluate  # noqa: E402
from tokenbench.train.checkpoints import all_token_path, dagger_round_path, encoder_path  # noqa: E402
from tokenbench.train.recipe import Recipe  # noqa: E402
from tokenbench.train.trainer import Trainer  # noqa: E402


def next_round_profile(profile: Profile) -> Profile:
    """The profile with one DAgger round more than it runs."""
    rounds = Recipe.for_profile(profile).dagger.rounds
    train = {**profile.train, "dagger": {**profile.train.get("dagger", {}), "rounds": rounds + 1}}
    return dataclasses.replace(profile, train=train)


def prepare(src: Path, out: Path, profile: Profile, llm_tag: str = "proxy") -> None:
    """OUT = the encoder and stage-2 checkpoints of SRC, its final all-token model as round R's file."""
    rounds = Recipe.for_profile(profile).dagger.rounds
    target = dagger_round_path(out, llm_tag, rounds)
    if target.is_file():
        return  # prepared before (resume)
    if not all_token_path(src, llm_tag).is_file():
        raise SystemExit(f"{src} has no all-token model ({all_token_path(src, llm_tag)})")
    for suffix in (".safetensors", ".json"):
        enc = encoder_path(src).with_suffix(suffix)
        encoder_path(out).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(enc, encoder_path(out).with_suffix(suffix))
    (out / llm_tag).mkdir(parents=True, exist_ok=True)
    for path in sorted((src / llm_tag).glob("all-token-*")):  # behaviour cloning, rounds 1..R-1
        shutil.copy2(path, out / llm_tag / path.name)
    for suffix in (".json", ".safetensors"):  # the checkpoint last: its presence marks "prepared"
        shutil.copy2(all_token_path(src, llm_tag).with_suffix(suffix), target.with_suffix(suffix))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("train", "drive"))
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=None, help="train: the R-round weights directory")
    ap.add_argument("--data", type=Path, required=True, help="its data directory (DAgger rounds 1..R)")
    ap.add_argument("--out", type=Path, required=True, help="the pilot's weights directory")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--track", default="long")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    ap.add_argument("--json", type=Path, default=None, help="drive: resumable results record")
    args = ap.parse_args(argv)
    base = get_profile(args.profile)
    profile = next_round_profile(base)
    out = args.out.resolve()
    if args.command == "train":
        if args.weights is None:
            raise SystemExit("train needs --weights (the R-round model's directory)")
        if args.weights.resolve() == out:
            raise SystemExit("--out must differ from --weights (the source is never written)")
        prepare(args.weights.resolve(), out, base)
        trainer = Trainer(profile, out, args.data.resolve(), None, "base", progress=True,
                          workers=args.workers)
        start = time.perf_counter()
        trainer.encoder()
        trainer.all_token()
        print(f"round {Recipe.for_profile(profile).dagger.rounds}: {time.perf_counter() - start:.0f} s; "
              f"timings {trainer.timings}")
        return 0
    torch.set_num_threads(1)
    trainer = Trainer(profile, out, args.data.resolve(), None, "base", progress=False)
    trainer.encoder()
    path, chash = trainer.all_token_ckpt()
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run `train` first")
    trainer.load_base(path, chash)
    policy = ModelPolicy(trainer.base, seed=trainer.recipe.seed,
                         name=f"all-round{Recipe.for_profile(profile).dagger.rounds}")
    route_ids = args.routes.split(",") if args.routes else None
    _, summary = evaluate(args.track, policy, runs=args.runs, route_ids=route_ids, results_path=args.json,
                          agent_config={"pilot": "next_dagger_round", "weights": str(out)})
    ds = summary["ds"]
    print(f"{policy.name} {args.track}: DS {ds['mean']:.1f} ± {ds['std']:.1f}  "
          f"RC {summary['rc']['mean']:.1f}  IS {summary['is']['mean']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
