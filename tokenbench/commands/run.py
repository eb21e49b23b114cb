"""`tokenbench run`: the full comparison in one command (see docs/run.md).

    tokenbench run --reducers all --budget 120
    tokenbench run --reducers storm,qformer --budgets 30,60,120,240 --tracks tiny,short,long --runs 3
    tokenbench run --profile smoke --executor ray --address auto
    tokenbench run --reducers all,random,storm --tracks tiny,short,long --replicates 3   # over 3 trainings
    tokenbench run ... --replicates 4 --grow --out DIR   # DIR's finished 3-replicate run, one more replicate

Everything is validated before the output directory is created: a refused run touches nothing.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..errors import UsageError
from ..profiles import PROFILES, PROTOCOLS, get_profile
from ..run.grid import DEVICES


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run", help="evaluate reducers in closed loop and report driving quality and cost",
        description="Evaluate every (reducer, budget, track, run) cell in closed loop, measure each "
                    "(reducer, budget)'s cost in a separate uncontended phase, write results.csv and "
                    "report.md. Rerunning the same command resumes: finished cells are never recomputed.",
    )
    p.add_argument("--reducers", default="all",
                   help="'all' (every reducer), or a comma list of ids and wildcards, e.g. 'storm*,qformer' "
                        "(default: all)")
    budgets = p.add_mutually_exclusive_group()
    budgets.add_argument("--budget", type=int, help="visual tokens after reduction (default: the profile's)")
    budgets.add_argument("--budgets", help="a budget sweep, e.g. 30,60,120,240")
    p.add_argument("--tracks", help="comma list of tiny,short,long (default: per profile, see docs/run.md)")
    p.add_argument("--runs", type=int,
                   help="runs per cell; run r uses traffic seed SEED + r (default: per profile)")
    p.add_argument("--routes-per-track", help="drive K routes of each track, evenly spread over its "
                                               "route file, or 'all' (default: per profile)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default: 0)")
    p.add_argument("--replicates", type=int, default=1,
                   help="training replicates 0..N-1 of every model: replicate S > 0 refits the last DAgger "
                        "round and stage 3 with seed + S (trained first if missing; docs/model.md "
                        "'Training replicates'); the report adds the mean and std over them (default: 1)")
    p.add_argument("--profile", default="default", choices=sorted(PROFILES),
                   help="model geometry (default: default)")
    p.add_argument("--protocol", default="finetune", choices=PROTOCOLS,
                   help="finetune: each reducer trained with the model; "
                        "plug: plugged into the all-token model")
    p.add_argument("--device", default="cpu", choices=DEVICES, help="(default: cpu)")
    p.add_argument("--workers", type=int,
                   help="local: worker processes (default: the number of cores; 0 = in this process); "
                        "ray: actors (default: as many as the cluster's CPUs allow)")
    p.add_argument("--out", type=Path, help="output directory (default: runs/<profile>-<protocol>)")
    p.add_argument("--executor", default="local", choices=["local", "ray"], help="(default: local)")
    p.add_argument("--address", help="Ray cluster address (with --executor ray), e.g. auto or ray://host:10001")
    p.add_argument("--cpus-per-worker", type=float, default=1.0,
                   help="Ray: CPUs each actor reserves (default: 1)")
    p.add_argument("--gpus-per-worker", type=float,
                   help="Ray: GPUs each actor reserves (default: 1 with --device cuda, else 0)")
    p.add_argument("--max-attempts", type=int, default=3,
                   help="attempts per cell when its worker dies mid-cell (default: 3)")
    p.add_argument("--cost-threads", type=int, default=1,
                   help="torch threads of the cost measurement (default: 1; see docs/run.md)")
    p.add_argument("--grow", action="store_true",
                   help="--out holds a finished or partial run of a smaller grid (fewer reducers, budgets, "
                        "tracks, runs or replicates, all else equal): keep its cells and run only the new "
                        "ones (docs/run.md 'Growing a run')")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (report.md is still written)")
    p.set_defaults(func=main)


def _routes_per_track(text: str | None, default: int | None) -> int | None:
    if text is None:
        return default
    if text.strip().lower() == "all":
        return None
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"--routes-per-track {text!r}: expected a positive integer or 'all'") from None
    if value < 1:
        raise UsageError(f"--routes-per-track must be >= 1 (or 'all'), got {value}")
    return value


def _evaluator_spec() -> str:
    from ..run.evaluate import REAL_EVALUATOR, evaluator_spec_from_env, resolve_evaluator_class

    spec = evaluator_spec_from_env()
    if spec == REAL_EVALUATOR:
        return spec
    target, _, name = spec.rpartition(":")
    if target.endswith(".py"):  # absolute, so workers started elsewhere find the same file
        spec = f"{Path(target).resolve()}:{name}"
    try:
        resolve_evaluator_class(spec)
    except (ValueError, ImportError) as err:
        raise UsageError(str(err)) from None
    return spec


def build(args: argparse.Namespace) -> tuple[Any, Any, Path, dict[tuple[str, int], int]]:
    """Validate the arguments into (RunConfig, Execution, out, visual_tokens); raises UsageError."""
    from ..run import grid, validate
    from ..run.driver import Execution

    profile = get_profile(args.profile)
    defaults = grid.PROFILE_DEFAULTS[profile.name]
    reducer_ids = validate.resolve_reducers(args.reducers, args.protocol)
    try:
        if args.budgets is not None:
            budgets = grid.parse_int_list(args.budgets, "--budgets")
        else:
            budgets = (args.budget if args.budget is not None else profile.budget,)
        tracks = (grid.parse_name_list(args.tracks, grid.TRACKS, "track") if args.tracks is not None
                  else defaults.tracks)
    except ValueError as err:
        raise UsageError(str(err)) from None
    validate.check_budgets(budgets, profile)
    runs = defaults.runs if args.runs is None else args.runs
    validate.check_positive("--runs", runs)
    validate.check_positive("--replicates", args.replicates)
    validate.check_positive("--workers", args.workers, minimum=0)
    validate.check_positive("--max-attempts", args.max_attempts)
    validate.check_positive("--cost-threads", args.cost_threads)
    if args.cpus_per_worker <= 0 or (args.gpus_per_worker is not None and args.gpus_per_worker < 0):
        raise UsageError("--cpus-per-worker must be > 0 and --gpus-per-worker >= 0")
    routes = _routes_per_track(args.routes_per_track, defaults.routes_per_track)
    validate.check_device(args.device)
    if args.executor == "ray":
        from ..run.executor_ray import import_ray

        import_ray()
    elif args.address:
        raise UsageError("--address only applies to --executor ray")
    keeps_all, visual_tokens = validate.reducer_shapes(reducer_ids, budgets, profile)

    config = grid.RunConfig(
        reducers=reducer_ids, budgets=budgets, tracks=tracks, runs=runs, seed=args.seed, profile=profile.name,
        protocol=args.protocol, device=args.device, routes_per_track=routes, cost_threads=args.cost_threads,
        evaluator=_evaluator_spec(), total_tokens=profile.total_tokens, keeps_all=keeps_all,
        replicates=args.replicates,
    )
    from ..run.evaluate import resolve_evaluator_class

    check = getattr(resolve_evaluator_class(config.evaluator), "check", None)
    if check is not None:
        try:
            check(config)
        except ValueError as err:
            raise UsageError(str(err)) from None
    workers = args.workers
    if workers is None and args.executor == "local":
        workers = os.cpu_count() or 1
    execution = Execution(
        executor=args.executor, workers=workers, address=args.address, max_attempts=args.max_attempts,
        cpus_per_worker=args.cpus_per_worker, gpus_per_worker=args.gpus_per_worker,
        progress=not args.no_progress, plots=not args.no_plots,
    )
    out = args.out if args.out is not None else Path("runs") / f"{profile.name}-{args.protocol}"
    return config, execution, out, visual_tokens


def main(args: argparse.Namespace) -> int:
    from ..run.driver import execute
    from ..run.rundir import check_run_dir

    config, execution, out, visual_tokens = build(args)
    # read-only: refuses another configuration's directory before any write
    mode = check_run_dir(out, config, grow=args.grow)
    return execute(config, out, execution, visual_tokens, grow=mode == "grow")
