"""Pilot: does a second DAgger round make the all-token model drive better closed loop?

DAgger (Ross, Gordon & Bagnell 2011) iterates: the newest policy drives, the expert labels the states
it reaches, and training goes on over everything gathered so far. The recipe runs one round
(`DaggerRecipe`); its closed-loop failures are at junctions, turning and yielding (docs/model.md), i.e.
states the round-1 model reaches but the round-1 learner (the behaviour-cloned model) seldom did.
This pilot:

1. collects a second round: the weights directory's all-token model (the round-1 result) drives
   `--episodes` episodes per recipe track, the privileged expert labels every step, seed offsets from
   `--seed` (105: after the expert data's 100-101 and round 1's 102-104; evaluation uses 0, 1, 2),
   into <data>/dagger-round2-<learner hash>/<track>/ (resumable per episode);
2. trains on expert + round-1 + round-2 samples exactly as the round-1 fit is trained (going on from
   the round-1 weights, `Recipe.dagger.optim`, instruction-kind balanced batches, the recipe's seed);
3. compares both models: open-loop error on the held-out expert episodes, and the closed loop on
   `--tracks` (every route, traffic seed offsets 0 .. --runs - 1), one route per task in `--workers`
   processes.

    python scripts/pilot_dagger_round2.py --weights DIR [--data DIR] [--runs 3] [--tracks tiny,short,long]
                                          [--out DIR]

The fit is what `tokenbench train` does with `Recipe.dagger.rounds = 2` (bit for bit on the smoke
profile, tests/train/test_pipeline.py); this script measures it against the shipped model without
retraining every reducer.

Writes <out>/pilot.json and <out>/all-token-round2.safetensors (a pilot, never loaded by `tokenbench`).

A record of the experiment that led to two rounds: since it the default profile runs
`Recipe.dagger.rounds = 2` (its shipped all-token model is this fit, made by `tokenbench train`), so the
script refuses a profile with more than one round; reproduce it at commit a7d7ce4.
Rerunning resumes: the collection per episode, the fit if its file exists, closed-loop routes already in
pilot.json are kept. No reducer is involved: stage 3 would train every reducer on the same aggregate.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from tokenbench.agent import ModelPolicy
from tokenbench.atomic import atomic_path, atomic_write_text
from tokenbench.metrics import mean_std
from tokenbench.profiles import get_profile
from tokenbench.sim.collect import CollectConfig
from tokenbench.sim.collect_workers import collect_in_workers
from tokenbench.sim.dagger import ExpertLabelledPolicy
from tokenbench.sim.dataset import config_hash
from tokenbench.sim.episode import run_route
from tokenbench.sim.tracks import load_track
from tokenbench.train.all_token import train_all_token
from tokenbench.train.balance import sample_weights
from tokenbench.train.checkpoints import load_prefixed, prefixed
from tokenbench.train.collect import load_all
from tokenbench.train.data import FeatureBank, FrameStore, SampleSet, encode_store
from tokenbench.train.evaluate import open_loop_errors
from tokenbench.train.recipe import Recipe
from tokenbench.train.trainer import Trainer
from tokenbench.train.weights_dirs import default_data_dir

MODELS = ("round1", "round2")
FIT_FILE = "all-token-round2.safetensors"


def load_model(profile: str, weights: Path, data: Path, which: str, fit: Path) -> Trainer:
    """A trainer whose base model holds the round-1 (the directory's all-token) or the round-2 weights."""
    trainer = Trainer(get_profile(profile), weights, data, None, "base", progress=False)
    trainer.encoder()
    trainer.all_token()  # finished: loads the directory's all-token model (round 1)
    if which == "round2":
        tensors = load_file(str(fit))
        for name in ("llm", "projector", "head"):
            load_prefixed(getattr(trainer.base, name), tensors, name, fit)
    trainer.base.eval()
    return trainer


_CACHE: dict[tuple, object] = {}


def cached_policy(key: tuple, labelled: bool):
    """One policy per worker process and model (key = load_model's arguments); one torch thread."""
    torch.set_num_threads(1)
    if (key, labelled) not in _CACHE:
        trainer = load_model(*key)
        policy = ModelPolicy(trainer.base, seed=trainer.recipe.seed)
        _CACHE[(key, labelled)] = ExpertLabelledPolicy(policy) if labelled else policy
    return _CACHE[(key, labelled)]


class LearnerFactory:
    """Picklable zero-argument factory of the round-2 learner (the round-1 model, expert-labelled)."""

    def __init__(self, key: tuple) -> None:
        self.key = key  # load_model's arguments

    def __call__(self):
        return cached_policy(self.key, labelled=True)


def drive_route(task: tuple) -> tuple[str, str, str, str, dict]:
    """One closed-loop route in a worker: (model, track, run, route id, result summary)."""
    key, which, track, run, route_id = task
    policy = cached_policy((*key[:3], which, key[3]), labelled=False)
    route = next(r for r in load_track(track) if r.id == route_id)
    r = run_route(route, policy, seed_offset=int(run))
    return which, track, run, route_id, {"ds": r.ds, "rc": r.rc, "is": r.is_, "end": r.termination}


def summary(routes: dict[str, dict]) -> dict:
    n = len(routes)
    ends: dict[str, int] = {}
    for r in routes.values():
        ends[r["end"]] = ends.get(r["end"], 0) + 1
    return {"ds": round(sum(r["ds"] for r in routes.values()) / n, 2),
            "rc": round(sum(r["rc"] for r in routes.values()) / n, 2),
            "is": round(sum(r["is"] for r in routes.values()) / n, 3), "ends": ends}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, required=True, help="a `tokenbench train` output directory")
    ap.add_argument("--data", type=Path, default=None, help="its data directory (default: the profile's)")
    ap.add_argument("--episodes", type=int, default=48, help="round-2 episodes per track (default 48)")
    ap.add_argument("--seed", type=int, default=105, help="seed offset of the round's first cycle")
    ap.add_argument("--tracks", default="tiny,short,long", help="closed-loop tracks")
    ap.add_argument("--runs", type=int, default=3, help="closed-loop runs, seed offsets 0..R-1 (default 3)")
    ap.add_argument("--routes", default=None, help="closed-loop route ids, comma-separated (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("pilot-dagger-round2"))
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    prof = get_profile(args.profile)
    if Recipe.for_profile(prof).dagger.rounds != 1:  # the pilot's baseline is a one-round model
        raise SystemExit(
            f"this pilot measures against the one-DAgger-round recipe, but profile {prof.name!r} now runs "
            f"{Recipe.for_profile(prof).dagger.rounds} rounds; reproduce it at commit a7d7ce4, whose shipped "
            "weights are the one-round model"
        )
    data = (args.data or default_data_dir(prof.name)).resolve()
    weights = args.weights.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    fit_path = (args.out / FIT_FILE).resolve()
    trainer = Trainer(prof, weights, data, None, "base", progress=True, workers=args.workers)
    recipe = trainer.recipe
    report_path = args.out / "pilot.json"
    report: dict = {"weights": str(args.weights), "episodes_per_track": args.episodes, "seed": args.seed,
                    "timings_s": {}}
    if report_path.is_file():  # resume
        report = json.loads(report_path.read_text())
        if (report.get("episodes_per_track"), report.get("seed")) != (args.episodes, args.seed):
            raise SystemExit(f"{report_path} holds a pilot with other --episodes / --seed: use another --out")

    # 1. round-2 collection: the round-1 model drives, the expert labels
    learner_hash = trainer.all_token_ckpt()[1]
    key = {"learner": learner_hash, "episodes": args.episodes, "seed": args.seed, "noise": 0.0}
    round2_dir = data / f"dagger-round2-{config_hash(key)[:12]}"
    collections = [(round2_dir / t, CollectConfig(track=t, seed=args.seed, noise=0.0, agent=round2_dir.name),
                    args.episodes) for t in recipe.data.tracks]
    start = time.perf_counter()
    learner = LearnerFactory((prof.name, weights, data, "round1", fit_path))
    collect_in_workers(collections, args.workers, learner, desc="DAgger round 2")
    report["timings_s"].setdefault("collect", round(time.perf_counter() - start, 1))

    # 2. features and the fit over expert + round 1 + round 2
    trainer.encoder()
    build = (prof.frames, prof.frame_stride, recipe.data.sample_stride, trainer.base.tokenizer,
             prof.text_tokens)
    store2 = FrameStore.from_episodes(load_all([c[0] for c in collections]))
    samples2, bank2 = SampleSet.build(store2, *build), encode_store(trainer.base.encoder, store2)
    base_samples, base_bank = trainer.samples("train+dagger"), trainer.bank("train+dagger")
    samples = SampleSet.concat(base_samples, samples2, base_bank.tokens.shape[0])
    bank = FeatureBank.concat(base_bank, bank2)
    report["samples"] = {"expert+round1": len(base_samples), "round2": len(samples2)}
    trainer.all_token()  # round 1 (the fit goes on from it)
    held = (trainer.bank("heldout"), trainer.samples("heldout"))
    report.setdefault("round1", {})["open_loop"] = open_loop_errors(trainer.base, *held, seed=recipe.seed)
    parts = {"llm": trainer.base.llm, "projector": trainer.base.projector, "head": trainer.base.head}
    if fit_path.is_file():  # a finished pilot fit is loaded, never redone or overwritten
        tensors = load_file(str(fit_path))
        for name, module in parts.items():
            load_prefixed(module, tensors, name, fit_path)
    else:
        fit = train_all_token(trainer.base, bank, samples, recipe, True, optim=recipe.dagger.optim,
                              desc="DAgger round 2", weights=sample_weights(samples.kinds, recipe.balance))
        report["timings_s"]["fit"] = round(fit.seconds, 1)
        tensors = {k: v.contiguous() for name, m in parts.items() for k, v in prefixed(m, name).items()}
        with atomic_path(fit_path) as tmp:
            save_file(tensors, tmp, metadata={"pilot": "scripts/pilot_dagger_round2.py"})
    report.setdefault("round2", {})["open_loop"] = open_loop_errors(trainer.base, *held, seed=recipe.seed)
    write(report_path, report)

    # 3. closed loop, one route per task; every finished route is saved at once (resume)
    tracks = args.tracks.split(",")
    chosen = set(args.routes.split(",")) if args.routes else None
    tasks = []
    for track in tracks:
        for run in map(str, range(args.runs)):
            for which in MODELS:
                done = report[which].setdefault("closed_loop", {}).setdefault(track, {}).setdefault(run, {})
                tasks += [((prof.name, weights, data, fit_path), which, track, run, r.id)
                          for r in load_track(track) if r.id not in done and (not chosen or r.id in chosen)]
    with mp.get_context("spawn").Pool(args.workers) if args.workers > 1 else nullcontext() as pool:
        finished = pool.imap_unordered(drive_route, tasks) if pool else map(drive_route, tasks)
        for which, track, run, route_id, result in tqdm(finished, total=len(tasks), desc="closed loop",
                                                        unit="route"):
            report[which]["closed_loop"][track][run][route_id] = result
            write(report_path, report)
        if pool:
            pool.close()  # the workers exit on their own; leaving the block would terminate() them
            pool.join()
    for which in MODELS:
        table = {}
        for track in tracks:
            runs = {run: summary(routes) for run, routes in report[which]["closed_loop"][track].items()}
            ds = mean_std([r["ds"] for r in runs.values()])  # sample std, as every table's
            table[track] = {"runs": runs, "ds_mean": round(ds["mean"], 2), "ds_std": round(ds["std"], 2)}
        report[which]["closed_loop_summary"] = table
    write(report_path, report)
    print(json.dumps({w: report[w]["closed_loop_summary"] for w in MODELS}, indent=2))
    print(json.dumps({w: report[w]["open_loop"] for w in MODELS}, indent=2))
    return 0


def write(path: Path, report: dict) -> None:
    atomic_write_text(path, json.dumps(report, indent=2))


if __name__ == "__main__":
    raise SystemExit(main())
