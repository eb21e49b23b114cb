"""`tokenbench drive`: closed-loop evaluation of an agent on a track; prints DS / RC / IS."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import UsageError
from ..profiles import PROTOCOLS

if TYPE_CHECKING:  # the CLI imports the simulator lazily (fast --help)
    from ..sim.policy import Policy

BASELINES = ("expert", "straight", "brake", "expert-visible")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "drive", help="drive an agent over a track and score it (DS / RC / IS)",
        description="Run an agent closed-loop on a track's routes and print driving score (DS), route "
                    "completion (RC) and infraction score (IS) per route and their means.")
    p.add_argument("--agent", default=None, choices=[*BASELINES, "model"],
                   help="expert, straight, brake, expert-visible (the expert seeing only the model's sensor "
                        "field), or model (default: model if --reducer is given)")
    p.add_argument("--track", required=True, help="tiny, short or long")
    p.add_argument("--seed", type=int, default=0, help="seed offset of the first run (0 = the track's seeds)")
    p.add_argument("--routes", default=None, help="comma-separated route ids (default: all)")
    p.add_argument("--runs", type=int, default=1, help="repeated runs with seed offsets seed..seed+runs-1")
    p.add_argument("--json", type=Path, default=None,
                   help="write results here (atomically; rerunning resumes, a finished file is kept)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    m = p.add_argument_group("model agents (tokenbench.agent)")
    m.add_argument("--reducer", default=None, help="visual-token reducer name (implies --agent model)")
    m.add_argument("--budget", type=int, default=120, help="visual tokens after reduction (default 120)")
    m.add_argument("--profile", default="default", help="run profile: smoke, default or paper")
    m.add_argument("--protocol", default="finetune", choices=PROTOCOLS,
                   help="finetune: the reducer trained with the model (stage 3); plug: plugged into the "
                        "all-token model (default: finetune, as tokenbench run)")
    m.add_argument("--weights", type=Path, default=None, help="model weights directory")
    m.add_argument("--llm", default=None, help="LLM: 'base', 'large' or a local checkpoint path")
    m.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    m.add_argument("--replicate", type=int, default=0, metavar="S",
                   help="training replicate S of the weights (docs/model.md 'Training replicates'; "
                   "default 0, the recipe's own)")
    p.set_defaults(func=run)


def build_policy(args: argparse.Namespace) -> tuple[Policy, dict[str, Any]]:
    """The agent the arguments name, and the config its records carry."""
    agent = args.agent or ("model" if args.reducer else None)
    if agent is None:
        raise UsageError("give --agent (expert, straight, brake, model) or --reducer NAME")
    if agent in BASELINES:
        if args.reducer:
            raise UsageError(f"--reducer only applies to model agents, not --agent {agent}")
        from ..sim.policy import make_policy

        return make_policy(agent), {"agent": agent}
    if not args.reducer:
        raise UsageError("--agent model needs --reducer NAME")
    if args.replicate < 0:
        raise UsageError(f"--replicate must be >= 0 (0 = the recipe's own training), got {args.replicate}")
    try:
        from ..agent import build_model_policy
    except ImportError as err:
        raise UsageError(f"model agents need tokenbench.agent (build_model_policy), which is not available "
                         f"here ({err})") from err
    protocol = args.protocol
    try:
        weights = args.weights
        if weights is None:  # the profile's weights: train what this cell lacks first (a no-op for the
            # shipped default weights at the profile's budget); trained beside a copy, never in the package
            from ..agent.policy import llm_arguments
            from ..train import ensure_trained, weights_dir

            llm_path, llm_size = llm_arguments(args.llm)
            weights = ensure_trained(args.profile, [args.reducer], protocol,
                                     weights_dir=weights_dir(args.profile), budget=args.budget,
                                     llm=llm_path, llm_size=llm_size, replicate=args.replicate)
        policy = build_model_policy(reducer=args.reducer, budget=args.budget, profile=args.profile,
                                    protocol=protocol, weights=weights, llm=args.llm, device=args.device,
                                    seed=args.seed, replicate=args.replicate)
    except (ValueError, FileNotFoundError) as err:
        raise UsageError(f"cannot build the model agent: {err}") from err
    config = {"agent": "model", "reducer": args.reducer, "budget": args.budget, "profile": args.profile,
              "protocol": protocol, "weights": str(args.weights) if args.weights else None,
              "llm": str(args.llm) if args.llm else None, "device": args.device}
    if args.replicate:  # only then: records made before replicates existed keep their configs
        config["replicate"] = args.replicate
    return policy, config


def run(args: argparse.Namespace) -> int:
    from ..sim.evaluate import RecordMismatch, evaluate
    from ..sim.tracks import TrackError, track_file

    try:
        track_file(args.track)
        if args.runs < 1:
            raise UsageError(f"--runs must be >= 1, got {args.runs}")
        if args.seed < 0:
            raise UsageError(f"--seed must be >= 0, got {args.seed}")
        route_ids = args.routes.split(",") if args.routes is not None else None
        policy, agent_config = build_policy(args)
        per_run, summary = evaluate(args.track, policy, seed=args.seed, runs=args.runs, route_ids=route_ids,
                                    results_path=args.json, agent_config=agent_config,
                                    progress=not args.no_progress)
    except (TrackError, RecordMismatch) as err:
        raise UsageError(str(err)) from err
    name = agent_config.get("reducer") or agent_config["agent"]
    print(f"{'run':>3} {'route':<6} {'DS':>6} {'RC':>6} {'IS':>5}  termination")
    for r, results in enumerate(per_run):
        for res in results:
            print(f"{r:>3} {res.route_id:<6} {res.ds:6.1f} {res.rc:6.1f} {res.is_:5.2f}  {res.termination}")
    for r, s in enumerate(summary["per_run"]):
        print(f"run {r} (seed {args.seed + r}) {name} {args.track}: DS {s['ds']:.1f}  RC {s['rc']:.1f}  "
              f"IS {s['is']:.2f}  ({s['routes']} routes, {s['km_driven']:.2f} km)")
    if args.runs > 1:
        ds, rc, is_ = summary["ds"], summary["rc"], summary["is"]
        print(f"mean over {args.runs} runs: DS {ds['mean']:.1f} ± {ds['std']:.1f}  RC {rc['mean']:.1f} ± "
              f"{rc['std']:.1f}  IS {is_['mean']:.2f} ± {is_['std']:.2f}")
    if args.json:
        print(f"results: {args.json}")
    return 0
