"""`Trainer`: what the training stages share (profile, recipe, directories, data, the base model),
and one method per stage; `tokenbench.train.pipeline.ensure_trained` decides which of them run.

    encoder()          stage 1: perception pretraining, then frozen
    all_token()        stage 2: behaviour cloning, then the recipe's DAgger rounds (ensure_round)
    labels()           the SToRM family's pseudo-labels of the stage-3 samples (cached)
    adapt(reducer, B)  stage 3: one reducer's projector + head + own parameters, encoder and LLM frozen

Each stage is skipped when its checkpoint exists with the current config hash and refused with another.
Data (frames, encoder features, samples) is loaded lazily and cached per split; the DAgger collections
run here or in worker processes (tokenbench.train.dagger_workers).
"""

from __future__ import annotations

import copy
import gc
import json
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from tokenbench.atomic import atomic_path, atomic_write_text
from tokenbench.model.build import build_mllm, build_reducer
from tokenbench.model.mllm import DrivingMLLM
from tokenbench.profiles import Profile
from tokenbench.sim.collect import CollectConfig
from tokenbench.sim.dataset import config_hash, read_manifest
from tokenbench.sim.tracks import load_track

from .adapt import adapt_reducer
from .all_token import train_all_token
from .balance import sample_weights
from .checkpoints import (
    adapt_path,
    all_token_path,
    behaviour_cloning_path,
    dagger_round_path,
    encoder_path,
    is_finished,
    load_checkpoint,
    load_prefixed,
    prefixed,
    report_path,
    save_checkpoint,
)
from .collect import ensure_data, load_all
from .data import FeatureBank, FrameStore, SampleSet, encode_store, split_episodes
from .encoder_stage import pretrain_errors, train_encoder
from .evaluate import open_loop_errors
from .hashes import (
    adapt_hash,
    all_token_hash,
    behaviour_cloning_hash,
    check_replicable,
    dagger_round_hash,
    encoder_hash,
    needs_pseudo_labels,
    uses_dagger,
)
from .keyframes import copycat_errors, keyframe_weights
from .pseudo_labels import sample_labels
from .recipe import Recipe


def log(msg: str) -> None:
    print(f"[tokenbench train] {msg}", file=sys.stderr, flush=True)


def with_reducer(base: DrivingMLLM, reducer: str, budget: int, seed: int) -> DrivingMLLM:
    """A model sharing base's frozen encoder and LLM, with its own reducer and a copy of projector/head."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # every reducer's parameters are initialised from the same seed
        red = build_reducer(base.profile, reducer, budget, base.hidden)
    model = DrivingMLLM(
        base.profile,
        base.encoder,
        red,
        copy.deepcopy(base.projector),
        base.llm,
        copy.deepcopy(base.head),
        base.tokenizer,
    )
    model.llm_choice, model.llm_tag = base.llm_choice, base.llm_tag
    return model.eval()


def write_report(checkpoint: Path, report: dict) -> None:
    atomic_write_text(report_path(checkpoint), json.dumps(report, indent=1, sort_keys=True) + "\n")


class Trainer:
    """Holds what the stages share (profile, recipe, directories, data, the base model)."""

    def __init__(
        self,
        profile: Profile,
        root: Path,
        data: Path,
        llm: Path | str | None,
        llm_size: str,
        progress: bool,
        workers: int = 1,
        replicate: int = 0,
    ) -> None:
        self.profile, self.root, self.data, self.progress = profile, root, data, progress
        self.llm, self.llm_size, self.workers = llm, llm_size, workers
        self.recipe = Recipe.for_profile(profile).for_replicate(replicate)
        check_replicable(self.recipe)
        self.base = build_mllm(profile, "all", llm_path=llm, llm_size=llm_size, seed=self.recipe.seed)
        # the samples the frozen all-token model last trained on; stage 3 and its pseudo-labels use them
        self.adapt_split = "train+dagger" if uses_dagger(self.recipe) else "train"
        self._stores: tuple[FrameStore, FrameStore] | None = None
        self._dagger_stores: dict[int, FrameStore] = {}
        self._banks: dict[str, FeatureBank] = {}
        self._samples: dict[str, SampleSet] = {}
        self.timings: dict[str, float] = {}

    # ---------------------------------------------------------------- hashes / paths
    def encoder_ckpt(self) -> tuple[Path, str]:
        return encoder_path(self.root), encoder_hash(self.profile, self.recipe)

    def all_token_ckpt(self) -> tuple[Path, str]:
        path = all_token_path(self.root, self.base.llm_tag, self.recipe.replicate)
        return path, all_token_hash(self.base, self.recipe)

    def behaviour_cloning_ckpt(self) -> tuple[Path, str]:
        if not uses_dagger(self.recipe):
            return self.all_token_ckpt()  # behaviour cloning is the whole of stage 2
        path = behaviour_cloning_path(self.root, self.base.llm_tag)
        return path, behaviour_cloning_hash(self.base, self.recipe)

    def round_ckpt(self, round_: int) -> tuple[Path, str]:
        """The model after DAgger round `round_` (0 = behaviour cloning; the last round = all-token)."""
        if round_ == 0:
            return self.behaviour_cloning_ckpt()
        if round_ == self.recipe.dagger.rounds:
            return self.all_token_ckpt()
        return dagger_round_path(self.root, self.base.llm_tag, round_), dagger_round_hash(
            self.base, self.recipe, round_
        )

    def adapt_ckpt(self, model: DrivingMLLM) -> tuple[Path, str]:
        red = model.reducer
        path = adapt_path(self.root, self.base.llm_tag, red.id, red.budget, self.recipe.replicate)
        return path, adapt_hash(model, self.recipe)

    def meta(self, stage: str, chash: str, **extra) -> dict:
        return {
            "config_hash": chash,
            "stage": stage,
            "profile": self.profile.name,
            "profile_hash": self.profile.config_hash(),
            "llm_tag": self.base.llm_tag,
            "recipe": self.recipe.to_dict(),
            **extra,
        }

    # ---------------------------------------------------------------- data
    def stores(self) -> tuple[FrameStore, FrameStore]:
        if self._stores is None:
            dirs = ensure_data(self.data, self.recipe, self.progress, self.workers)
            train, held = split_episodes(load_all(dirs), self.recipe.data.heldout_every)
            self._stores = FrameStore.from_episodes(train), FrameStore.from_episodes(held)
            log(
                f"data: {len(train)} training and {len(held)} held-out episodes, "
                f"{len(self._stores[0])} + {len(self._stores[1])} frames ({self.data})"
            )
        return self._stores

    def store(self, split: str) -> FrameStore:
        """Frames of a split: "train" / "heldout" (expert episodes) or "dagger<r>" (DAgger round r's)."""
        if split.startswith("dagger"):
            round_ = self.dagger_round_of(split)
            if round_ not in self._dagger_stores:
                self._dagger_stores[round_] = FrameStore.from_episodes(load_all(self.dagger_data(round_)))
            return self._dagger_stores[round_]
        if split not in ("train", "heldout"):
            raise ValueError(f"unknown split {split!r}")
        return self.stores()[0 if split == "train" else 1]

    def dagger_round_of(self, split: str) -> int:
        """The round r of a split "dagger<r>" / "train+dagger<r>" ("train+dagger": the last round)."""
        digits = split.removeprefix("train+").removeprefix("dagger")
        rounds = self.recipe.dagger.rounds
        if not digits and split == "train+dagger":
            return rounds
        if not digits.isdigit() or not 1 <= int(digits) <= rounds:
            raise ValueError(f"unknown split {split!r} (the recipe has DAgger rounds 1..{rounds})")
        return int(digits)

    def aggregate(self, round_: int) -> str:
        """The split of expert + DAgger rounds 1..round_ samples (what round `round_` trains on)."""
        return "train" if round_ == 0 else f"train+dagger{round_}"

    def parts(self, split: str) -> list[str]:
        """The splits an aggregate "train+dagger<r>" joins, in its frames' order: train, dagger1..r."""
        return ["train"] + [f"dagger{r}" for r in range(1, self.dagger_round_of(split) + 1)]

    def frame_count(self, split: str) -> int:
        """Frames of a split, aggregates included (a concatenated bank's length)."""
        if split.startswith("train+dagger"):
            round_ = self.dagger_round_of(split)
            return self.frame_count(self.aggregate(round_ - 1)) + len(self.store(f"dagger{round_}"))
        return len(self.store(split))

    def samples(self, split: str) -> SampleSet:
        """Samples of a split; "train+dagger<r>" = the expert training samples, then DAgger rounds 1..r
        in order; "train+dagger" = through the recipe's last round."""
        if split.startswith("train+dagger") and split not in self._samples:
            round_ = self.dagger_round_of(split)
            previous = self.aggregate(round_ - 1)
            self._samples[split] = SampleSet.concat(
                self.samples(previous), self.samples(f"dagger{round_}"), self.frame_count(previous)
            )
        if split not in self._samples:
            store = self.store(split)
            p = self.profile
            s = SampleSet.build(
                store,
                p.frames,
                p.frame_stride,
                self.recipe.data.sample_stride,
                self.base.tokenizer,
                p.text_tokens,
            )
            self._samples[split] = s.spread(self.recipe.eval_samples) if split == "heldout" else s
        return self._samples[split]

    def bank(self, split: str) -> FeatureBank:
        """Frozen-encoder features of every frame of a split, cached under <data>/cache/."""
        if split.startswith("train+dagger") and split not in self._banks:
            # one concatenation of the parts, the aggregates of earlier rounds not cached (each would be
            # another copy of most of the frames)
            self._banks[split] = FeatureBank.concat(*(self.bank(part) for part in self.parts(split)))
        if split not in self._banks:
            _, ehash = self.encoder_ckpt()
            name = self.dagger_dir(self.dagger_round_of(split)).name if split.startswith("dagger") else split
            path = self.data / "cache" / f"features-{ehash}-{name}.safetensors"
            store = self.store(split)
            if path.exists():
                t = load_file(str(path))
                bank = FeatureBank(t["tokens"], t["attn_received"], t["keys"])
            else:
                start = time.perf_counter()
                bank = encode_store(self.base.encoder, store, progress=self.progress)
                tensors = {"tokens": bank.tokens, "attn_received": bank.attn_received, "keys": bank.keys}
                with atomic_path(path) as tmp:
                    save_file(tensors, tmp)
                self.timings[f"encode features ({split})"] = time.perf_counter() - start
            if bank.tokens.shape[0] != len(store):
                raise RuntimeError(
                    f"{path} holds {bank.tokens.shape[0]} frames, the data has {len(store)}: "
                    f"the data changed; delete {path.parent}"
                )
            self._banks[split] = bank
        return self._banks[split]

    def speeds(self, split: str) -> torch.Tensor:
        """Ego speed [F] of every frame of a split, aggregates in the order their banks concatenate."""
        if split.startswith("train+dagger"):
            return torch.cat([self.store(part).speed for part in self.parts(split)])
        return self.store(split).speed

    def loss_weights(
        self, split: str, samples: SampleSet, draw: torch.Tensor | None
    ) -> torch.Tensor | None:
        """Stage 2's keyframe weights [S] of a split's samples under the batch draw `draw` (None when the
        recipe weights none: `Recipe.keyframe_weight` = 1; tokenbench/train/keyframes.py)."""
        if self.recipe.keyframe_weight == 1.0:
            return None
        errors = copycat_errors(self.speeds(split)[samples.frame_index].float(), samples.target)
        return keyframe_weights(errors, self.recipe.keyframe_ratio, self.recipe.keyframe_weight, draw)

    def release_data(self) -> None:
        """Drop the cached frames, features and samples (reloaded from disk if needed again): the
        stage-3 parent waits on its workers, each of which loads its own."""
        self._stores, self._dagger_stores, self._banks, self._samples = None, {}, {}, {}
        gc.collect()

    # ---------------------------------------------------------------- stage 1
    def encoder(self) -> None:
        path, chash = self.encoder_ckpt()
        if is_finished(path, chash):
            tensors, _ = load_checkpoint(path, chash)
            load_prefixed(self.base.encoder, tensors, "encoder", path)
            return
        train, held = self.stores()
        log(f"stage 1: encoder pretraining on {len(train)} frames")
        fit, heads = train_encoder(self.base.encoder, train, self.recipe, self.progress)
        errors = pretrain_errors(self.base.encoder, heads, held)
        save_checkpoint(path, prefixed(self.base.encoder, "encoder"), self.meta("encoder", chash))
        write_report(path, {"config_hash": chash, "fit": fit.to_dict(), "heldout": errors})
        self.timings["stage 1 encoder"] = fit.seconds
        log(f"stage 1 done in {fit.seconds:.0f} s; held-out {errors}")

    # ---------------------------------------------------------------- stage 2
    def load_base(self, path: Path, chash: str) -> None:
        """Load a stage-2 checkpoint (behaviour cloning or final) into the base model."""
        tensors, _ = load_checkpoint(path, chash)
        if self.base.llm_choice.is_proxy:
            load_prefixed(self.base.llm, tensors, "llm", path)
        load_prefixed(self.base.projector, tensors, "projector", path)
        load_prefixed(self.base.head, tensors, "head", path)

    def save_base(self, path: Path, chash: str, stage: str, report: dict) -> None:
        tensors = {**prefixed(self.base.projector, "projector"), **prefixed(self.base.head, "head")}
        if self.base.llm_choice.is_proxy:
            tensors.update(prefixed(self.base.llm, "llm"))
        save_checkpoint(path, tensors, self.meta(stage, chash, reducer="all"))
        write_report(path, {"config_hash": chash, "reducer": "all", **report})

    def all_token(self) -> None:
        path, chash = self.all_token_ckpt()
        if is_finished(path, chash):
            self.load_base(path, chash)
            return
        self.behaviour_cloning()
        if uses_dagger(self.recipe):
            self.dagger()

    def behaviour_cloning(self) -> None:
        path, chash = self.behaviour_cloning_ckpt()
        if is_finished(path, chash):
            self.load_base(path, chash)
            return
        samples = self.samples("train")
        log(f"stage 2: all-token model ({self.base.llm_tag}) on {len(samples)} expert samples")
        self.reinitialise_base()  # from the seed's initial weights, whatever the base held
        fit = train_all_token(self.base, self.bank("train"), samples, self.recipe, self.progress,
                              loss_weights=self.loss_weights("train", samples, None))
        errors = open_loop_errors(
            self.base, self.bank("heldout"), self.samples("heldout"), seed=self.recipe.seed
        )
        stage = "behaviour-cloning" if uses_dagger(self.recipe) else "all-token"
        self.save_base(path, chash, stage, {"fit": fit.to_dict(), "open_loop": errors})
        self.timings["stage 2 behaviour cloning"] = fit.seconds
        log(f"stage 2 (behaviour cloning) done in {fit.seconds:.0f} s; open-loop {errors}")

    # ---------------------------------------------------------------- stage 2: DAgger round
    def dagger_dir(self, round_: int = 1) -> Path:
        """<data>/dagger-<hash of the learner and the collection recipe>/: round `round_`'s episodes; not a
        collection itself (its tracks are its sub-directories), so stage 0's and stage 1's data never
        include it."""
        d = self.recipe.dagger
        key = {"learner": self.round_ckpt(round_ - 1)[1], "episodes": d.episodes, "seed": d.seed,
               "noise": d.noise} | ({"round": round_} if round_ > 1 else {})
        return self.data / f"dagger-{config_hash(key)[:12]}"

    def round_seed(self, track: str, round_: int) -> int:
        """Seed offset of a round's first cycle on `track`: after the cycles of the rounds before it."""
        d = self.recipe.dagger
        cycles = -(-d.episodes // len(load_track(track)))
        return d.seed + (round_ - 1) * cycles

    def dagger_config(self, track: str, round_: int = 1) -> CollectConfig:
        d = self.recipe.dagger
        return CollectConfig(track=track, seed=self.round_seed(track, round_), noise=d.noise,
                             agent=self.dagger_dir(round_).name)

    def dagger_data(self, round_: int = 1) -> list[Path]:
        """Round `round_`'s DAgger episodes, one collection per recipe track (collected here if missing:
        the previous round's model, the behaviour-cloned one for round 1, drives, the expert labels every
        step). Resumable per episode."""
        d = self.recipe.dagger
        dirs = {track: self.dagger_dir(round_) / track for track in self.recipe.data.tracks}
        todo = [t for t, out in dirs.items() if len(read_manifest(out).episodes) < d.episodes]
        if todo:
            start = time.perf_counter()
            learner = "the behaviour-cloned model" if round_ == 1 else f"round {round_ - 1}'s model"
            log(
                f"stage 2: DAgger collection{self.round_label(round_)}, {learner} drives {d.episodes} "
                f"episodes per track ({', '.join(todo)}; seed offsets from "
                f"{self.round_seed(todo[0], round_)}) into {self.dagger_dir(round_)}"
            )
            # The learner is always read from its checkpoint (the base model may hold later weights by
            # now, e.g. when stage 3 of another budget needs the data).
            if not is_finished(*self.round_ckpt(round_ - 1)):
                self.ensure_round(round_ - 1)
                if is_finished(*self.all_token_ckpt()):
                    self.load_base(*self.all_token_ckpt())
            # imported here: the worker module builds Trainers, so a top-level import would be a cycle
            from .dagger_workers import collect_dagger_track, run_dagger_workers

            if self.workers > 1:
                run_dagger_workers(self, todo, round_)
            else:
                for track in todo:
                    collect_dagger_track(self.job(track, round_), progress=self.progress)
            self.timings[f"stage 2 DAgger collection{self.round_label(round_)}"] = time.perf_counter() - start
        return list(dirs.values())

    def round_label(self, round_: int) -> str:
        return f" {round_}" if self.recipe.dagger.rounds > 1 else ""

    def job(self, track: str, round_: int = 1) -> tuple:
        """What a DAgger-collection process needs to rebuild this trainer and a round's learner for one
        track."""
        return (self.profile, self.root, self.data, self.llm, self.llm_size, round_, track)

    def reinitialise_base(self, seed: int | None = None) -> None:
        """LLM (proxy only), projector and head back to the seed's initial weights (what build_mllm
        gives before stage 2; seed: the recipe's unless given); the frozen encoder is kept."""
        fresh = build_mllm(
            self.profile, "all", llm_path=self.llm, llm_size=self.llm_size,
            seed=self.recipe.seed if seed is None else seed,
        )
        if self.base.llm_choice.is_proxy:
            self.base.llm.load_state_dict(fresh.llm.state_dict())
        self.base.projector.load_state_dict(fresh.projector.state_dict())
        self.base.head.load_state_dict(fresh.head.state_dict())

    def dagger(self) -> None:
        """Every DAgger round of the recipe; the base model ends holding the last (the all-token model)."""
        self.ensure_round(self.recipe.dagger.rounds)

    def ensure_round(self, round_: int) -> None:
        """Stage 2 through DAgger round `round_` (0 = behaviour cloning): each missing round is trained
        from the one before it; afterwards the base model holds round `round_`'s weights."""
        path, chash = self.round_ckpt(round_)
        if is_finished(path, chash):
            self.load_base(path, chash)
            return
        if round_ == 0:
            self.behaviour_cloning()
            return
        self.ensure_round(round_ - 1)
        dirs = self.dagger_data(round_)
        learner_ds = {p.name: mean_ds(read_manifest(p).episodes) for p in dirs}
        split = self.aggregate(round_)
        samples = self.samples(split)
        label = self.round_label(round_)
        log(f"stage 2: DAgger round{label} on {len(samples)} samples (expert + DAgger); "
            f"learner DS {learner_ds}")
        last = round_ == self.recipe.dagger.rounds
        # a training replicate refits the last round only, with its own seed
        recipe = self.recipe.replicated_fit() if last else self.recipe
        if self.recipe.replicate and last:
            label += f" (training replicate {self.recipe.replicate}, seed {recipe.seed})"
        self.load_base(*self.round_ckpt(round_ - 1))  # goes on from the learner
        if recipe.dagger.restart:
            self.reinitialise_base(recipe.seed)
        draw = sample_weights(samples.kinds, recipe.balance)
        fit = train_all_token(
            self.base,
            self.bank(split),
            samples,
            recipe,
            self.progress,
            optim=recipe.dagger.optim,
            desc=f"stage 2: DAgger round{label}",
            weights=draw,
            loss_weights=self.loss_weights(split, samples, draw),
        )
        errors = open_loop_errors(self.base, self.bank("heldout"), self.samples("heldout"), seed=recipe.seed)
        report = {"fit": fit.to_dict(), "open_loop": errors, "dagger_learner_ds": learner_ds}
        if self.recipe.dagger.rounds > 1:
            report["dagger_round"] = round_
        self.save_base(path, chash, "all-token" if last else f"dagger-round{round_}", report)
        self.timings[f"stage 2 DAgger round{label}"] = fit.seconds
        log(f"stage 2 (DAgger round{label}) done in {fit.seconds:.0f} s; open-loop {errors}")

    # ---------------------------------------------------------------- pseudo-labels
    def adapt_samples(self) -> SampleSet:
        return self.samples(self.adapt_split).spread(self.recipe.adapt_samples)

    def labels(self) -> torch.Tensor:
        """Pseudo-labels [S_adapt, T*N] of the stage-3 samples (one all-token pass each, cached)."""
        _, ahash = self.all_token_ckpt()
        samples = self.adapt_samples()
        key = config_hash({"all_token": ahash, "pseudo": self.recipe.pseudo.__dict__, "n": len(samples)})
        path = self.data / "cache" / f"pseudo-labels-{key}.safetensors"
        if path.exists():
            return load_file(str(path))["labels"]
        start = time.perf_counter()
        pseudo, bank = self.recipe.pseudo, self.bank(self.adapt_split)
        labels = sample_labels(self.base, bank, samples, pseudo.causal, pseudo.normalise,
                               progress=self.progress)
        with atomic_path(path) as tmp:
            save_file({"labels": labels}, tmp)
        self.timings["pseudo-labels"] = time.perf_counter() - start
        log(f"pseudo-labels for {len(samples)} samples in {time.perf_counter() - start:.0f} s")
        return labels

    # ---------------------------------------------------------------- stage 3
    def adapt(self, reducer: str, budget: int) -> None:
        recipe = self.recipe.replicated_fit()  # the recipe itself unless this is a training replicate
        model = with_reducer(self.base, reducer, budget, recipe.seed)
        path, chash = self.adapt_ckpt(model)
        if is_finished(path, chash):
            return
        samples = self.adapt_samples()
        labels = self.labels() if needs_pseudo_labels(model.reducer) else None
        fit = adapt_reducer(model, self.bank(self.adapt_split), samples, recipe, labels, self.progress)
        errors = open_loop_errors(model, self.bank("heldout"), self.samples("heldout"), seed=recipe.seed)
        tensors = {
            **prefixed(model.projector, "projector"),
            **prefixed(model.head, "head"),
            **prefixed(model.reducer, "reducer"),
        }
        save_checkpoint(path, tensors, self.meta("adapt", chash, reducer=reducer, budget=budget))
        write_report(
            path,
            {
                "config_hash": chash,
                "reducer": reducer,
                "budget": budget,
                "fit": fit.to_dict(),
                "open_loop": errors,
            },
        )
        self.timings[f"stage 3 {reducer}@{budget}"] = fit.seconds
        log(f"stage 3 {reducer}@{budget} done in {fit.seconds:.0f} s; open-loop {errors}")


def mean_ds(episodes: list[dict]) -> float:
    return round(sum(e["ds"] for e in episodes) / max(1, len(episodes)), 2)

