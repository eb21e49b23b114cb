"""`tokenbench collect`: drive the expert (with control noise) and record episodes for training."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "collect", help="record expert driving episodes (dataset.py format, resumable)",
        description="Drive the rule-based expert over a track's routes (cycling, distinct seeds) with "
                    "short control-noise bursts, and write each episode (safetensors) plus a manifest. "
                    "Rerunning resumes; a directory holding another config is refused.")
    p.add_argument("--track", required=True, help="tiny, short or long")
    p.add_argument("--episodes", type=int, required=True, help="total episodes the directory should hold")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: data/episodes/<track>)")
    p.add_argument("--seed", type=int, default=0, help="seed offset of the first cycle over the routes")
    p.add_argument("--noise", type=float, default=0.02,
                   help="probability per step of starting a 0.5-1.5 s control-noise burst (default 0.02)")
    p.add_argument("--routes", default="track", choices=["track", "variants"],
                   help="the track's own routes (default) or their maneuver variants: the same junctions "
                        "driven to every other exit (training data, tokenbench.sim.variants)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..sim import dataset
    from ..sim.collect import CollectConfig, CollectionConfigError, collect
    from ..sim.tracks import TrackError, track_file

    try:
        track_file(args.track)
        if args.episodes < 1:
            raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
        if args.seed < 0:
            raise UsageError(f"--seed must be >= 0, got {args.seed}")
        if not 0.0 <= args.noise <= 1.0:
            raise UsageError(f"--noise must be a probability in [0, 1], got {args.noise}")
        name = args.track if args.routes == "track" else f"variants-{args.track}"
        out = args.out or Path("data") / "episodes" / name
        config = CollectConfig(track=args.track, seed=args.seed, noise=args.noise, routes=args.routes)
        manifest = collect(out, config, args.episodes, progress=not args.no_progress)
    except (TrackError, CollectionConfigError, dataset.DatasetError) as err:
        raise UsageError(str(err)) from err
    steps = sum(e["steps"] for e in manifest.episodes)
    print(f"{out}: {len(manifest.episodes)} episodes, {steps} steps (config {manifest.config_hash})")
    return 0
