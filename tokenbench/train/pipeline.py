"""`ensure_trained`: run the training stages that are missing, skip the finished ones, return the weights dir.

    stage 0  data        expert episodes (collected with the simulator if the data directory is empty)
    stage 1  encoder     perception pretraining, then frozen                 -> encoder.safetensors
    stage 2  all-token   proxy LLM + projector + head by behaviour cloning -> <llm>/all-token-bc.safetensors;
             then the DAgger round: the cloned model drives the recipe's tracks while the expert labels
             (<data>/dagger-<hash>/<track>/), training goes on over expert + DAgger samples, then frozen
                                                      -> <llm>/all-token.safetensors
             (recipe.dagger.rounds = R > 1: round r's learner is round r-1's model, written to
             <llm>/all-token-round<r>.safetensors for r < R; training goes on over expert + rounds 1..r)
             (with no DAgger round, recipe.dagger.episodes = 0, behaviour cloning writes all-token directly)
             pseudo-labels for the stage-3 samples (cached, shared by every reducer that trains on them)
    stage 3  adapt       per reducer: projector + head + reducer -> <llm>/adapt/<id>@<budget>.safetensors
                         (on the samples the all-token model last trained on: expert + DAgger)

A training replicate S > 0 (`replicate`, docs/model.md "Training replicates") refits the last DAgger round
and stage 3 with seed + S beside these (<llm>/all-token-replicate<S>.safetensors, adapt/<id>@<budget>-
replicate<S>.safetensors); everything before the last round, the data included, is the recipe's own.

Resumable at stage granularity: a stage whose checkpoint exists with the current config hash is skipped
(never retrained, never overwritten); one with another hash is refused (CheckpointError). Encoder features
and pseudo-labels are cached under <data>/cache/, keyed by the hash of what produced them. Stage 3 can
run its reducers, and the DAgger collection its tracks, in several worker processes (`workers`), one
torch thread each; stage 3 in this process also runs at one thread (`adapt.STAGE3_THREADS`, which
every stage-3 fit pins), so that `workers` never changes its weights; the other single-process stages
use `recipe.threads` (0 = every core).

Files: this one decides what runs (and runs stage 3 in worker processes); `trainer.py` holds each
stage's code (`Trainer`); `dagger_workers.py` the DAgger collection processes; `weights_dirs.py`
where the shipped and the user's weights and the data live.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path

import reducers as reducer_lib
from tokenbench.model.build import resolve_profile
from tokenbench.profiles import PROTOCOLS, Profile

from .adapt import STAGE3_THREADS
from .checkpoints import is_finished
from .hashes import needs_pseudo_labels
from .threads import torch_threads
from .trainer import Trainer, log, with_reducer
from .weights_dirs import default_data_dir, default_weights_dir, is_packaged, user_weights_dir


def expand_reducers(items: Sequence[str]) -> list[str]:
    """Reducer ids (or wildcards) -> ids. In a list, "all" is the identity reducer's id, as in a
    comma spec (the CLI's `--reducers all` alone means every reducer; it resolves before calling)."""
    if isinstance(items, str):
        raise TypeError("reducers must be a list of ids, e.g. ['storm', 'random']")
    out: list[str] = []
    for item in items:
        ids = ["all"] if item == "all" else reducer_lib.resolve(item)
        out.extend(r for r in ids if r not in out)
    return out


def missing_adapt(trainer: Trainer, ids: Sequence[str], budget: int) -> list[str]:
    out = []
    for rid in ids:
        if not reducer_lib.get_class(rid).keeps_count:
            continue  # the identity reducer's model is the all-token model
        model = with_reducer(trainer.base, rid, budget, trainer.recipe.seed)
        path, chash = trainer.adapt_ckpt(model)
        if not is_finished(path, chash):
            out.append(rid)
    return out


def ensure_trained(
    profile: str | Profile,
    reducers: Sequence[str] = ("all",),
    protocol: str = "finetune",
    *,
    data_dir: Path | str | None = None,
    weights_dir: Path | str | None = None,
    progress: bool = True,
    budget: int | None = None,
    llm: str | Path | None = None,
    llm_size: str = "base",
    workers: int = 1,
    threads: int | None = None,
    replicate: int = 0,
) -> Path:
    """Train only what `reducers` under `protocol` still need; return the weights directory.

    threads: torch threads of this process (None = the recipe's; its 0 = every core).
    replicate: a training replicate S > 0 (the last DAgger round and stage 3 refitted with seed + S,
    beside the recipe's own checkpoints, which it trains first if they are missing).
    """
    prof = resolve_profile(profile)
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r} (choose {', '.join(PROTOCOLS)})")
    ids = expand_reducers(list(reducers))
    if protocol == "plug":
        learned = [r for r in ids if reducer_lib.get_class(r).learned]
        if learned:
            raise ValueError(
                f"protocol 'plug' runs training-free reducers only; {', '.join(learned)} "
                f"are learned (use protocol 'finetune')"
            )
    budget = prof.budget if budget is None else int(budget)
    root = Path(weights_dir) if weights_dir is not None else default_weights_dir(prof)
    data = Path(data_dir) if data_dir is not None else default_data_dir(prof)
    trainer = Trainer(prof, root, data, llm, llm_size, progress, workers, replicate)
    recipe = trainer.recipe
    n_threads = recipe.threads if threads is None else threads
    with torch_threads(n_threads or os.cpu_count() or 1):
        need_enc = not is_finished(*trainer.encoder_ckpt())
        need_base = not is_finished(*trainer.all_token_ckpt())
        todo = missing_adapt(trainer, ids, budget) if protocol == "finetune" else []
        if (need_enc or need_base or todo) and is_packaged(root):
            root = trainer.root = user_weights_dir(prof, root)
            log(f"the shipped weights lack what this needs; training it in {root} (a copy of them plus it)")
            need_enc = not is_finished(*trainer.encoder_ckpt())
            need_base = not is_finished(*trainer.all_token_ckpt())
            todo = missing_adapt(trainer, ids, budget) if protocol == "finetune" else []
        if not (need_enc or need_base or todo):
            return root
        start = time.perf_counter()
        trainer.encoder()
        trainer.all_token()
        if todo and any(
            needs_pseudo_labels(with_reducer(trainer.base, r, budget, recipe.seed).reducer) for r in todo
        ):
            trainer.labels()
        if workers > 1 and len(todo) > 1:
            # cache features before the workers start
            trainer.bank(trainer.adapt_split), trainer.bank("heldout")
            trainer.release_data()  # the parent and N workers each holding every frame ran out of memory
            run_workers(prof, todo, budget, root, data, llm, llm_size, workers, replicate)
        else:
            # the workers' one thread for the open-loop evaluation too (the fit pins it itself, adapt.py)
            with torch_threads(STAGE3_THREADS):
                for rid in todo:
                    trainer.adapt(rid, budget)
        trainer.timings["total"] = time.perf_counter() - start
        log("timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in trainer.timings.items()))
    return root


def _worker(args: tuple) -> None:
    prof, ids, budget, root, data, llm, llm_size, replicate = args
    ensure_trained(
        prof,
        ids,
        "finetune",
        data_dir=data,
        weights_dir=root,
        progress=False,
        budget=budget,
        llm=llm,
        llm_size=llm_size,
        workers=1,
        threads=STAGE3_THREADS,
        replicate=replicate,
    )


def run_workers(
    prof: Profile, todo: list[str], budget: int, root: Path, data: Path, llm: Path | str | None,
    llm_size: str, workers: int,
    replicate: int = 0,
) -> None:
    """Stage 3 in `workers` processes, one reducer per task (a free worker takes the next one, so the
    slow SToRM variants do not pile up in one process)."""
    import multiprocessing as mp

    log(f"stage 3 in {workers} processes: {', '.join(todo)}")
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        jobs = [(prof, [r], budget, root, data, llm, llm_size, replicate) for r in todo]
        pool.map(_worker, jobs, chunksize=1)
        pool.close()  # the workers exit on their own; leaving the block would terminate() them
        pool.join()


