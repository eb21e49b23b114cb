"""One DAgger round for the all-token model (an experiment, not part of the default recipe yet).

The shipped all-token model drives every route of the recipe's tracks while the privileged expert
labels each step (tokenbench.sim.dagger); the episodes are written in the dataset format beside the
expert collection, so that `tokenbench train --data DIR` trains on both (the commands below retrain
stage 2 only, as the experiment in docs/model.md "Recipe history" did):

    python scripts/dagger_round.py --out data/dagger-exp     # writes data/dagger-exp/dagger-<track>/
    # data/dagger-exp/<track> -> the expert collection (symlinks made here, from --expert-data)
    mkdir -p data/w-dagger && cp tokenbench/assets/weights/default/encoder.* data/w-dagger/  # keep stage 1
    tokenbench train --profile default --data data/dagger-exp --out data/w-dagger \
        --protocol plug --reducers random

Traffic seeds: offset --seed (default 102; the expert collection uses 100 and 101, evaluation 0, 1, 2).
Resumable (tokenbench.sim.collect): a rerun skips finished episodes.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.agent import build_model_policy  # noqa: E402
from tokenbench.run.evaluate import files_hash  # noqa: E402
from tokenbench.sim.collect import CollectConfig, collect  # noqa: E402
from tokenbench.sim.dagger import ExpertLabelledPolicy  # noqa: E402
from tokenbench.sim.tracks import load_track  # noqa: E402
from tokenbench.train import data_dir, weights_dir  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, default=None, help="the learner's weights (default: shipped)")
    ap.add_argument("--expert-data", type=Path, default=None,
                    help="the expert collection to link beside (default: tokenbench.train.data_dir)")
    ap.add_argument("--tracks", default="tiny,short,long")
    ap.add_argument("--cycles", type=int, default=1, help="passes over each track's routes")
    ap.add_argument("--seed", type=int, default=102)
    ap.add_argument("--noise", type=float, default=0.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    weights = args.weights or weights_dir(args.profile)
    expert_data = args.expert_data or data_dir(args.profile)
    tracks = args.tracks.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    for track in tracks:
        link = args.out / track
        if not link.exists() and (expert_data / track).is_dir():
            link.symlink_to((expert_data / track).resolve())
    learner = build_model_policy("all", None, profile=args.profile, weights=weights, train_missing=False)
    agent = f"dagger-{files_hash(weights)[:8]}"
    for track in tracks:
        config = CollectConfig(track=track, seed=args.seed, noise=args.noise, agent=agent)
        episodes = args.cycles * len(load_track(track))
        policy = ExpertLabelledPolicy(learner)
        manifest = collect(args.out / f"dagger-{track}", config, episodes, policy=policy)
        ds = [e["ds"] for e in manifest.episodes]
        print(f"{track}: {len(ds)} episodes driven by the learner, mean DS {sum(ds) / len(ds):.1f}")


if __name__ == "__main__":
    main()
