"""Pilot: refit the last stage-2 round (and stage 3) of a trained model under recipe overrides.

Every recipe pilot so far (docs/model.md "Recipe history") was judged against one training of the
shipped recipe, so a difference of a few DS could be the training's own noise. This pilot refits the
last DAgger round of a trained model, from the same start (round R-1's weights), on the same data, for
the same 1,200 steps, with recipe fields overridden (`--set seed=1`: only the batch draw differs, a
replicate that measures that noise; `--set lateral_weight=3` or `--set all_token_loss=l2`: a lever),
then adapts the chosen reducers (stage 3, the same recipe with the same overrides) and drives them
closed loop. The data, the encoder, behaviour cloning and rounds 1..R-1 are the source's, untouched.

    python scripts/pilot_refit_last_round.py collect --weights SRC --data DATA --out OUT [--workers 2]
    python scripts/pilot_refit_last_round.py train --weights SRC --data DATA --out OUT --set seed=1 \
        [--set lateral_weight=3] [--reducers random,qformer,storm] [--budget 120]
    python scripts/pilot_refit_last_round.py drive --weights SRC --data DATA --out OUT --set seed=1 \
        --reducer all --track long [--runs 3] --json F
    python scripts/pilot_refit_last_round.py pairs --weights SRC --data DATA --out OUT --set seed=1 \
        --twins TWINS [--every 8 --offset 0] --json F

`collect`: the data a refit trains on, into DATA if missing (stage 0's expert episodes and every
DAgger round's, each round driven by SRC's model of the round before, then the frozen encoder's
features of every frame): the recipe's deterministic collection, as `tokenbench train` makes it, so that
a refit can run where only the shipped weights are; `--workers N` collects in N processes. It trains
nothing and takes no `--set`.

`--stage3-only`: keep SRC's all-token model as it is (copied) and apply the overrides to stage 3 alone
(`--set seed=1 --stage3-only`: how far a reducer's row moves with its adaptation's seed alone).

`--labels-from FILE`: stage 3 of the SToRM family trains on the pseudo-labels in FILE (a cached
`<data>/cache/pseudo-labels-*.safetensors` of another all-token model, for the same stage-3 samples)
instead of its own all-token model's: a transplant that tells whether a SToRM row follows its labels or
the frozen LLM it is adapted to. FILE's content hash enters stage 3's config hash only; with it, `--set`
may be left out (`--stage3-only --labels-from FILE`: the source's model, another model's labels).

`pairs`: the refitted all-token model (float16-rounded as `drive` drives it) scored open loop on the
vehicle twins of a `scripts/pilot_vehicle_twins.py collect` folder TWINS, exactly as that script's
`pairs` scores its arms and the shipped model (the share of the traffic's slow-down the plan shows, and
the pair R^2; reports/pilot-vehicle-twins, reports/probe-vehicle-tokens); `--json F` keeps the row
(never overwritten).

`--set KEY=VALUE`: a Recipe field (dotted for nested ones, e.g. dagger.optim.lr=2e-3), VALUE as JSON;
the fields that would change the data, the encoder or the rounds before the last (data.*, encoder.*,
dagger.episodes, ...) are not what a refit can change and are refused. `train` copies SRC's encoder and
stage-2 checkpoints before the last round into OUT (SRC is never written), fits the last round and stage
3 for each reducer; both resume (a finished checkpoint is kept). `drive` evaluates one of OUT's models
(the record of `tokenbench drive --json`, resumable), every tensor rounded through float16 first as
`python -m tokenbench.train.ship` stores the shipped weights, so that the rows compare with the shipped
model's (reports/default-tracks). The policy seed (a stochastic reducer's per-step draws) stays 0, as in
`tokenbench run`: only the training differs.

A seed enters everything the refit trains: the batch draw of the last round and of stage 3, the initial
values of a reducer's own parameters (`with_reducer`), its stochastic draws in training. The pilot's
checkpoints carry their own config hashes (the source's hash plus the overrides), so they are never
mistaken for the pipeline's, and their pseudo-labels are cached under a key of their own.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

from safetensors.torch import load_file  # noqa: E402

from tokenbench.agent import ModelPolicy  # noqa: E402
from tokenbench.model.mllm import DrivingMLLM  # noqa: E402
from tokenbench.profiles import Profile, get_profile  # noqa: E402
from tokenbench.sim.dataset import config_hash  # noqa: E402
from tokenbench.sim.evaluate import evaluate  # noqa: E402
from tokenbench.train.checkpoints import (  # noqa: E402
    all_token_path,
    behaviour_cloning_path,
    dagger_round_path,
    encoder_path,
    load_checkpoint,
    load_prefixed,
)
from tokenbench.train.hashes import needs_pseudo_labels  # noqa: E402
from tokenbench.train.recipe import Recipe, apply_overrides, parse_overrides  # noqa: E402
from tokenbench.train.ship import as_shipped  # noqa: E402
from tokenbench.train.threads import torch_threads  # noqa: E402
from tokenbench.train.trainer import Trainer, with_reducer  # noqa: E402

# Recipe fields a refit of the last round may override: how the last round and stage 3 are fitted.
# Anything else (the data, the encoder, the DAgger collection, the rounds) would make the copied
# checkpoints and the data folders not the ones the overridden recipe describes.
REFITTABLE = ("seed", "lateral_weight", "all_token_loss", "keyframe_weight", "keyframe_ratio", "balance",
              "dagger.optim", "adapt")
# What stage 3 reads of the recipe (a --stage3-only refit may override these).
STAGE3 = ("seed", "lateral_weight", "balance", "adapt")
# In the refit's config hashes and its drive records: the name of this script's first version (a
# seed-only refit, `--seed S`), kept so that the checkpoints and records it made read the same.
TAG = {"pilot": "last_round_seed"}


def refit_overrides(items: list[str]) -> dict:
    """`--set` items as nested overrides (recipe.parse_overrides), refusing fields a refit of the last
    round cannot change."""
    for item in items:
        key = item.partition("=")[0]
        if not any(key == k or key.startswith(k + ".") for k in REFITTABLE):
            raise SystemExit(f"--set {key}: a refit of the last round changes only {', '.join(REFITTABLE)}")
    try:
        return parse_overrides(items)
    except ValueError as err:
        raise SystemExit(f"--set: {err}") from None


def label(overrides: dict, prefix: str = "") -> str:
    """{"seed": 1, "dagger": {"optim": {"lr": 0.002}}} -> "seed=1,dagger.optim.lr=0.002"."""
    parts = []
    for key, value in overrides.items():
        if isinstance(value, dict):
            parts.append(label(value, f"{prefix}{key}."))
        else:
            parts.append(f"{prefix}{key}={value}")
    return ",".join(parts)


class RefitTrainer(Trainer):
    """The pipeline's Trainer with the overridden recipe for the last DAgger round and stage 3.

    Hashes of everything before the last round are the source recipe's, so the copied checkpoints, the
    DAgger data folders and the feature cache are found; the last round's and stage 3's hashes are the
    source's plus the overrides."""

    def __init__(self, profile: Profile, root: Path, data: Path, overrides: dict, progress: bool,
                 stage3_only: bool = False, labels_from: Path | None = None) -> None:
        super().__init__(profile, root, data, None, "base", progress)
        if self.recipe.dagger.episodes < 1:
            raise SystemExit(f"profile {profile.name!r} has no DAgger round to refit")
        self.source_recipe = self.recipe
        self.recipe = apply_overrides(self.recipe, overrides, "--set")
        if self.recipe == self.source_recipe and labels_from is None:
            raise SystemExit(f"--set {label(overrides) or '(none)'} is the source recipe: that refit is the "
                             "source model")
        if stage3_only and not all(k in STAGE3 for k in overrides):
            raise SystemExit(f"--stage3-only: stage 3 uses only {', '.join(STAGE3)} of the recipe")
        self.overrides = overrides | ({"stage3_only": True} if stage3_only else {})
        self.stage3_only = stage3_only
        self.labels_from = labels_from
        # stage 3 only: the all-token model (and its hash) is the one the labels are transplanted into
        self.stage3_keys = {"labels_from": file_digest(labels_from)} if labels_from else {}

    @contextmanager
    def hashing_as_source(self) -> Iterator[None]:
        """The pipeline's own hash methods, computed with the source recipe (restores on exit, nests)."""
        saved, self.recipe = self.recipe, self.source_recipe
        try:
            yield
        finally:
            self.recipe = saved

    def encoder_ckpt(self) -> tuple[Path, str]:
        with self.hashing_as_source():
            return super().encoder_ckpt()

    def behaviour_cloning_ckpt(self) -> tuple[Path, str]:
        with self.hashing_as_source():
            return super().behaviour_cloning_ckpt()

    def round_ckpt(self, round_: int) -> tuple[Path, str]:
        if round_ == self.recipe.dagger.rounds:
            return self.all_token_ckpt()
        with self.hashing_as_source():
            return super().round_ckpt(round_)

    def all_token_ckpt(self) -> tuple[Path, str]:
        with self.hashing_as_source():
            path, source = super().all_token_ckpt()
        return path, (source if self.stage3_only else self.refitted(source))

    def adapt_ckpt(self, model: DrivingMLLM) -> tuple[Path, str]:
        with self.hashing_as_source():
            path, source = super().adapt_ckpt(model)
        return path, self.refitted(source, **self.stage3_keys)

    def refitted(self, source_hash: str, **extra: str) -> str:
        return config_hash({"source": source_hash, **TAG, **self.overrides, **extra})

    def labels(self) -> torch.Tensor:
        """The pipeline's pseudo-labels, or with `labels_from` that file's (checked against the stage-3
        samples: one row per sample, one column per visual token)."""
        if self.labels_from is None:
            return super().labels()
        labels = load_file(str(self.labels_from)).get("labels")
        want = (len(self.adapt_samples()), self.profile.total_tokens)
        if labels is None or tuple(labels.shape) != want:
            got = None if labels is None else tuple(labels.shape)
            raise SystemExit(f"--labels-from {self.labels_from}: 'labels' of shape {got}, expected {want} "
                             "(the stage-3 samples x visual tokens of this data and profile)")
        return labels


def file_digest(path: Path) -> str:
    """The first 16 hex digits of a file's sha256: what a transplanted label file is keyed by."""
    if not path.is_file():
        raise SystemExit(f"--labels-from {path}: no such file")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def prepare(src: Path, out: Path, rounds: int, llm_tag: str = "proxy", stage3_only: bool = False) -> None:
    """OUT = SRC's encoder and its stage-2 checkpoints before the last round (with `stage3_only` its
    all-token model too; never stage 3)."""
    if not encoder_path(src).is_file():
        raise SystemExit(f"{src} has no encoder ({encoder_path(src)})")
    keep = [behaviour_cloning_path(src, llm_tag)]
    keep += [dagger_round_path(src, llm_tag, r) for r in range(1, rounds)]
    if stage3_only:
        keep.append(all_token_path(src, llm_tag))
    for path in [encoder_path(src), *keep]:
        if not path.is_file():
            raise SystemExit(f"{src} lacks {path.name}, which the refit starts from")
    for path in [encoder_path(src), *keep]:
        dest = out / path.relative_to(src)
        if dest.is_file():
            continue  # prepared before (resume); a copy is never refreshed
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path.with_suffix(".json"), dest.with_suffix(".json"))
        shutil.copy2(path, dest)


def collect(profile: Profile, src: Path, out: Path, data: Path, workers: int) -> int:
    """DATA's episodes and feature caches for a refit of SRC (missing ones collected / encoded)."""
    if workers < 1:
        raise SystemExit(f"--workers {workers}: need at least 1")
    prepare(src, out, Recipe.for_profile(profile).dagger.rounds)
    trainer = Trainer(profile, out, data, None, "base", True, workers=workers)  # the source recipe's hashes
    start = time.perf_counter()
    with torch_threads(os.cpu_count() or 1):
        trainer.encoder()
        for split in (trainer.aggregate(trainer.recipe.dagger.rounds), "heldout"):
            trainer.samples(split)
            trainer.bank(split)
    print(f"collect: {data} holds the refit's data ({time.perf_counter() - start:.0f} s; timings "
          f"{trainer.timings})")
    return 0


def load_model(trainer: RefitTrainer, reducer: str, budget: int) -> DrivingMLLM:
    trainer.encoder()
    path, chash = trainer.all_token_ckpt()
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run `train` first")
    trainer.load_base(path, chash)
    if reducer == "all":
        return trainer.base
    model = with_reducer(trainer.base, reducer, budget, trainer.recipe.seed)
    path, chash = trainer.adapt_ckpt(model)
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run `train --reducers {reducer}` first")
    tensors, _ = load_checkpoint(path, chash)
    load_prefixed(model.projector, tensors, "projector", path)
    load_prefixed(model.head, tensors, "head", path)
    load_prefixed(model.reducer, tensors, "reducer", path)
    return model


def load_twins_pilot():
    """scripts/pilot_vehicle_twins.py, whose `pairs` measure this script's `pairs` reports (no package)."""
    spec = importlib.util.spec_from_file_location("pilot_vehicle_twins",
                                                  Path(__file__).with_name("pilot_vehicle_twins.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pairs(args: argparse.Namespace, profile: Profile, out: Path, overrides: dict,
          labels_from: Path | None) -> int:
    if args.twins is None:
        raise SystemExit("pairs needs --twins (a scripts/pilot_vehicle_twins.py collect folder)")
    if args.json is not None and args.json.exists():
        raise SystemExit(f"{args.json} exists: a finished row is never overwritten")
    if args.every < 1 or not 0 <= args.offset < args.every:
        raise SystemExit(f"--every {args.every} / --offset {args.offset}: need every >= 1 and "
                         "0 <= offset < every")
    torch.set_num_threads(os.cpu_count() or 1)
    trainer = RefitTrainer(profile, out, args.data.resolve(), overrides, False, args.stage3_only, labels_from)
    model = as_shipped(load_model(trainer, "all", profile.budget)).eval()
    row = {**TAG, **trainer.overrides, "weights": str(out),
           **load_twins_pilot().pairs_row(model, args.twins.resolve(), profile.name, args.every, args.offset)}
    text = json.dumps(row)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=("collect", "train", "drive", "pairs"))
    ap.add_argument("--profile", default="default")
    ap.add_argument("--weights", type=Path, required=True, help="the trained source weights directory")
    ap.add_argument("--data", type=Path, required=True, help="its data directory (with its DAgger rounds)")
    ap.add_argument("--out", type=Path, required=True, help="the pilot's weights directory")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a recipe override of the refit (repeatable), e.g. seed=1 or lateral_weight=3")
    ap.add_argument("--stage3-only", action="store_true",
                    help="keep the source's all-token model; the overrides apply to stage 3 alone")
    ap.add_argument("--labels-from", type=Path, default=None, metavar="FILE",
                    help="stage 3 of the SToRM family on these cached pseudo-labels (another model's)")
    ap.add_argument("--reducers", default="random,qformer,storm", help="train: stage-3 reducers")
    ap.add_argument("--reducer", default="all", help="drive: the model to drive")
    ap.add_argument("--budget", type=int, default=None)
    ap.add_argument("--track", default="long")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None,
                    help="drive: resumable results record; pairs: the row (never overwritten)")
    ap.add_argument("--twins", type=Path, default=None, help="pairs: a pilot_vehicle_twins.py collect folder")
    ap.add_argument("--workers", type=int, default=1, help="collect: processes of the collections")
    ap.add_argument("--every", type=int, default=8, help="pairs: every k-th collected episode")
    ap.add_argument("--offset", type=int, default=0, help="pairs: the first of those episodes")
    args = ap.parse_args(argv)
    profile = get_profile(args.profile)
    source = Recipe.for_profile(profile)
    overrides = refit_overrides(args.overrides)
    labels_from = args.labels_from.resolve() if args.labels_from else None
    src, out = args.weights.resolve(), args.out.resolve()
    if src == out:
        raise SystemExit("--out must differ from --weights (the source is never written)")
    if args.command == "collect":
        if overrides or labels_from is not None:
            raise SystemExit("collect takes no --set or --labels-from: the data are the source recipe's")
        return collect(profile, src, out, args.data.resolve(), args.workers)
    if not overrides and labels_from is None:
        raise SystemExit("give at least one --set KEY=VALUE or --labels-from FILE (an empty refit is the "
                         "source model)")
    budget = profile.budget if args.budget is None else args.budget
    if args.command == "train":
        prepare(src, out, source.dagger.rounds, stage3_only=args.stage3_only)
        trainer = RefitTrainer(profile, out, args.data.resolve(), overrides, True, args.stage3_only,
                               labels_from)
        start = time.perf_counter()
        with torch_threads(os.cpu_count() or 1):
            trainer.encoder()
            trainer.all_token()
            ids = [r for r in args.reducers.split(",") if r]
            models = {r: with_reducer(trainer.base, r, budget, trainer.recipe.seed) for r in ids}
            if any(needs_pseudo_labels(m.reducer) for m in models.values()):
                trainer.labels()
            for reducer in models:
                trainer.adapt(reducer, budget)
        print(f"refit {label(trainer.overrides)} ({args.reducers}): {time.perf_counter() - start:.0f} s; "
              f"timings {trainer.timings}")
        return 0
    if args.command == "pairs":
        return pairs(args, profile, out, overrides, labels_from)
    torch.set_num_threads(1)
    trainer = RefitTrainer(profile, out, args.data.resolve(), overrides, False, args.stage3_only, labels_from)
    model = as_shipped(load_model(trainer, args.reducer, budget))
    policy = ModelPolicy(model, seed=0)
    refit = trainer.overrides | (trainer.stage3_keys if args.reducer != "all" else {})
    _, summary = evaluate(args.track, policy, runs=args.runs, results_path=args.json,
                          agent_config={**TAG, **refit, "weights": str(out)})
    ds = summary["ds"]
    print(f"{policy.name} (refit {label(refit)}) {args.track}: "
          f"DS {ds['mean']:.1f} ± {ds['std']:.1f}  RC {summary['rc']['mean']:.1f}  "
          f"IS {summary['is']['mean']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
