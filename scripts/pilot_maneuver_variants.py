"""Pilot: do maneuver variants in the DAgger round's data make the all-token model read the instruction?

The question (docs/model.md, "Recipe history"): the all-token model turns where its training routes
turned, from how their junctions look, and swapping "left" / "right" in the text changes nothing. A
maneuver variant (tokenbench.sim.variants) drives the same junction approach to another exit, so in
its samples only the text says where to go. This pilot:

1. collects `--variants` expert episodes per track on the maneuver variants (into
   <data>/variants-<track>/, resumable; the same collection `DataRecipe.variants` makes), every 8th
   episode held out as in stage 0;
2. trains the DAgger round exactly as `tokenbench train` does (from the behaviour-cloning checkpoint,
   `Recipe.dagger.optim`, instruction-kind balanced batches, seed) on expert + DAgger + variant samples;
3. compares it with the weights directory's own all-token model (the same round without variants):
   the instruction probe (scripts/probe_instruction_following.py's numbers) on the held-out variant
   episodes and on the expert's held-out episodes, and the closed loop on `--track` (every route,
   traffic seed offsets 0 .. --runs - 1) for both.

    python scripts/pilot_maneuver_variants.py --weights DIR [--data DIR] [--variants 22] [--runs 3]
                                              [--out DIR]

Writes <out>/pilot.json and <out>/all-token-variants.safetensors (a pilot, not a pipeline checkpoint:
it is never loaded by `tokenbench`). Rerunning resumes: the fit is loaded if its file exists, and
closed-loop runs already in pilot.json are kept (so `--runs 3` after a `--runs 1` adds runs 1 and 2).
All reducers would get the same data if the recipe adopted it; no reducer is involved here.

It compares against the one-DAgger-round recipe of its day; since the default profile runs two rounds
the script refuses a profile with more than one: reproduce it at commit a7d7ce4.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from tokenbench.agent import ModelPolicy
from tokenbench.atomic import atomic_path, atomic_write_text
from tokenbench.metrics import mean_std
from tokenbench.profiles import get_profile
from tokenbench.sim.collect_workers import collect_in_workers
from tokenbench.sim.dataset import load_episodes
from tokenbench.sim.episode import run_track
from tokenbench.train.all_token import train_all_token
from tokenbench.train.balance import sample_weights
from tokenbench.train.checkpoints import load_prefixed, prefixed
from tokenbench.train.collect import recipe_collections
from tokenbench.train.data import FeatureBank, FrameStore, SampleSet, encode_store, split_episodes
from tokenbench.train.instruction_probe import instruction_probe
from tokenbench.train.recipe import Recipe
from tokenbench.train.trainer import Trainer
from tokenbench.train.weights_dirs import default_data_dir

KINDS = ("turn_left", "turn_right", "go_straight", "change_lane_left", "change_lane_right")


def closed_loop(model, track: str, seed: int, routes: list[str] | None, offset: int) -> dict:
    """The track's routes once (traffic seed offset `offset`): mean DS / RC / IS, how episodes ended, DS
    per route."""
    results = run_track(track, ModelPolicy(model.eval(), seed=seed), seed=offset, route_ids=routes)
    ends: dict[str, int] = {}
    for r in results:
        ends[r.termination] = ends.get(r.termination, 0) + 1
    n = len(results)
    return {"ds": round(sum(r.ds for r in results) / n, 2), "rc": round(sum(r.rc for r in results) / n, 2),
            "is": round(sum(r.is_ for r in results) / n, 3), "ends": ends,
            "per_route": {r.route_id: round(r.ds, 1) for r in results}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, required=True, help="a `tokenbench train` output directory")
    ap.add_argument("--data", type=Path, default=None, help="its data directory (default: the profile's)")
    ap.add_argument("--variants", type=int, default=22, help="variant episodes per track (default 22)")
    ap.add_argument("--track", default="tiny", help="closed-loop track (default tiny)")
    ap.add_argument("--runs", type=int, default=1, help="closed-loop runs, seed offsets 0..R-1 (default 1)")
    ap.add_argument("--routes", default=None, help="closed-loop route ids, comma-separated (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--lateral", type=float, default=4.0)
    ap.add_argument("--out", type=Path, default=Path("pilot-variants"))
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    prof = get_profile(args.profile)
    if Recipe.for_profile(prof).dagger.rounds != 1:  # the pilot's baseline is a one-round model
        raise SystemExit(
            f"this pilot measures against the one-DAgger-round recipe, but profile {prof.name!r} now runs "
            f"{Recipe.for_profile(prof).dagger.rounds} rounds; reproduce it at commit a7d7ce4, whose shipped "
            "weights are the one-round model"
        )
    data = args.data or default_data_dir(prof.name)
    args.out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(prof, args.weights, data, None, "base", progress=True, workers=args.workers)
    recipe = trainer.recipe
    d = recipe.data
    report_path = args.out / "pilot.json"
    report: dict = {"weights": str(args.weights), "variants_per_track": args.variants, "timings_s": {}}
    if report_path.is_file():  # resume: finished closed-loop runs are kept
        report = json.loads(report_path.read_text())
        if report.get("variants_per_track") != args.variants:
            raise SystemExit(f"{report_path} holds a pilot with {report.get('variants_per_track')} variants "
                             f"per track, not {args.variants}: use another --out")

    start = time.perf_counter()
    # the very collections stage 0 makes when the recipe has `variants`
    with_variants = dataclasses.replace(recipe, data=dataclasses.replace(d, variants=args.variants))
    collections = [c for c in recipe_collections(data, with_variants) if c[1].routes == "variants"]
    collect_in_workers(collections, args.workers, desc="variants")
    report["timings_s"].setdefault("collect", round(time.perf_counter() - start, 1))
    episodes = [ep for out, _, _ in collections for ep in load_episodes(out)]
    train_eps, held_eps = split_episodes(episodes, d.heldout_every)
    report["variant_episodes"] = {"train": len(train_eps), "heldout": len(held_eps)}

    trainer.encoder()
    encoder = trainer.base.encoder
    build = (prof.frames, prof.frame_stride, d.sample_stride, trainer.base.tokenizer, prof.text_tokens)
    v_train, v_held = FrameStore.from_episodes(train_eps), FrameStore.from_episodes(held_eps)
    v_samples, v_bank = SampleSet.build(v_train, *build), encode_store(encoder, v_train)
    checks = {"heldout_variants": (SampleSet.build(v_held, *build), encode_store(encoder, v_held)),
              "heldout_expert": (trainer.samples("heldout"), trainer.bank("heldout"))}
    base_samples, base_bank = trainer.samples("train+dagger"), trainer.bank("train+dagger")
    samples = SampleSet.concat(base_samples, v_samples, base_bank.tokens.shape[0])
    bank = FeatureBank.concat(base_bank, v_bank)
    report["samples"] = {"expert+dagger": len(base_samples), "variants": len(v_samples)}

    def probes() -> dict:
        return {f"probe_{name}": instruction_probe(trainer.base, s, b, prof.text_tokens, args.lateral,
                                                   KINDS, unthresholded=("go_straight",))
                for name, (s, b) in checks.items()}

    trainer.all_token()  # the directory's own all-token model (finished: loads it)
    report["without_variants"] = {**report.get("without_variants", {}), **probes()}
    ckpt = args.out / "all-token-variants.safetensors"
    parts = {"llm": trainer.base.llm, "projector": trainer.base.projector, "head": trainer.base.head}
    if ckpt.is_file():  # a finished pilot fit is loaded, never redone or overwritten
        tensors = load_file(str(ckpt))
        for name, module in parts.items():
            load_prefixed(module, tensors, name, ckpt)
    else:
        trainer.load_base(*trainer.behaviour_cloning_ckpt())
        weights = sample_weights(samples.kinds, recipe.balance)
        fit = train_all_token(trainer.base, bank, samples, recipe, True, optim=recipe.dagger.optim,
                              desc="DAgger round + variants", weights=weights)
        report["timings_s"]["fit"] = round(fit.seconds, 1)
        tensors = {k: v.contiguous() for name, m in parts.items() for k, v in prefixed(m, name).items()}
        with atomic_path(ckpt) as tmp:
            save_file(tensors, tmp, metadata={"pilot": "scripts/pilot_maneuver_variants.py"})
    report["with_variants"] = {**report.get("with_variants", {}), **probes()}
    write(report_path, report)

    # Closed loop, one entry per (model, seed offset), saved after each, so a rerun goes on where it stopped.
    routes = args.routes.split(",") if args.routes else None
    models = {"with_variants": lambda: None, "without_variants": trainer.all_token}
    for side, prepare in models.items():
        runs = report[side].setdefault("closed_loop", {})
        todo = [str(k) for k in range(args.runs) if str(k) not in runs]
        if todo:
            prepare()
        for k in todo:
            runs[k] = closed_loop(trainer.base, args.track, recipe.seed, routes, int(k))
            write(report_path, report)
    for side in models:
        ds = [r["ds"] for r in report[side]["closed_loop"].values()]
        spread = mean_std(ds)  # sample std, as every table's
        report[side]["closed_loop_ds"] = {"runs": len(ds), "mean": round(spread["mean"], 2),
                                          "std": round(spread["std"], 2)}
    write(report_path, report)
    print(json.dumps(report, indent=2))
    return 0


def write(path: Path, report: dict) -> None:
    atomic_write_text(path, json.dumps(report, indent=2))


if __name__ == "__main__":
    raise SystemExit(main())
