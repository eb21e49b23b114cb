"""Where does a model agent lose its driving score: steering or speed? Drive it with split control.

Runs a track with `tokenbench.sim.split_control.SplitControlPolicy`: the model's path at the privileged
expert's speed (`--path-from learner`), or the expert's path at the model's speed (`--path-from
expert`). Compared with the model alone and the expert alone (`tokenbench drive`), the two tell how much
of the gap is speed choice (braking behind slower cars) and how much is steering and route choice.
A diagnostic: the mixed agent reads privileged state through the expert and is no benchmark row.

    python scripts/split_control.py --track long --runs 3 --path-from learner --json OUT.json
        [--reducer all] [--budget 120] [--weights DIR]

Prints DS / RC / IS per run, their mean ± std, and how the episodes ended. `--json` makes it resumable
(the record of `tokenbench drive --json`).
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from pathlib import Path

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from tokenbench.agent import build_model_policy  # noqa: E402
from tokenbench.sim.evaluate import evaluate  # noqa: E402
from tokenbench.sim.split_control import SOURCES, SplitControlPolicy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reducer", default="all")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", default=None, help="weights directory (default: the shipped ones)")
    ap.add_argument("--track", default="long")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0, help="seed offset of the first run")
    ap.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    ap.add_argument("--path-from", default="learner", choices=SOURCES,
                    help="whose path is driven; the speed is the other's (default: learner)")
    ap.add_argument("--json", type=Path, default=None, help="resumable results record")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = build_model_policy(args.reducer, args.budget, profile=args.profile, weights=args.weights,
                               seed=args.seed)
    policy = SplitControlPolicy(model, path_from=args.path_from)
    config = {"reducer": args.reducer, "budget": args.budget, "profile": args.profile,
              "weights": args.weights, "path_from": args.path_from}
    route_ids = args.routes.split(",") if args.routes else None
    per_run, summary = evaluate(args.track, policy, seed=args.seed, runs=args.runs, route_ids=route_ids,
                                results_path=args.json, agent_config=config)
    for r, s in enumerate(summary["per_run"]):
        print(f"run {r} (seed {args.seed + r}) {policy.name} {args.track}: DS {s['ds']:.1f}  "
              f"RC {s['rc']:.1f}  IS {s['is']:.2f}")
    ds, rc, is_ = summary["ds"], summary["rc"], summary["is"]
    print(f"mean over {args.runs} runs: DS {ds['mean']:.1f} ± {ds['std']:.1f}  RC {rc['mean']:.1f}  "
          f"IS {is_['mean']:.2f}")
    ends = Counter(res.termination for results in per_run for res in results)
    print("episode ends: " + ", ".join(f"{k} {v}" for k, v in ends.most_common()))


if __name__ == "__main__":
    main()
