"""The DAgger collection in worker processes: each builds a round's learner once (read from its
checkpoint, never trained) and drives episodes while the privileged expert labels every step.
"""

from __future__ import annotations

from functools import partial

import torch

from tokenbench.agent import ModelPolicy
from tokenbench.sim.collect import collect
from tokenbench.sim.collect_workers import collect_in_workers
from tokenbench.sim.dagger import ExpertLabelledPolicy

from .checkpoints import is_finished
from .trainer import Trainer


def collect_dagger_track(job: tuple, progress: bool = False) -> None:
    """One track's DAgger episodes of one round: the round's learner (read from its checkpoint) drives,
    the expert labels. `job` = Trainer.job(track, round); runs in a worker process or the trainer's own."""
    *learner_key, track = job
    trainer, policy = build_learner(tuple(learner_key))
    round_ = learner_key[-1]
    collect(
        trainer.dagger_dir(round_) / track,
        trainer.dagger_config(track, round_),
        trainer.recipe.dagger.episodes,
        progress=progress,
        policy=policy,
    )


_LEARNER: list = []  # [(key, (trainer, policy))]: the one learner of this process


def build_learner(key: tuple) -> tuple[Trainer, ExpertLabelledPolicy]:
    """A trainer and the DAgger policy of one round (key = Trainer.job(...)[:6]: the trainer's arguments
    and the round). The learner must be finished: it is loaded, never trained."""
    *args, round_ = key
    trainer = Trainer(*args, progress=False)
    trainer.encoder()
    path, chash = trainer.round_ckpt(round_ - 1)
    if not is_finished(path, chash):
        raise RuntimeError(f"DAgger round {round_}'s learner {path} is not trained")
    trainer.load_base(path, chash)
    return trainer, ExpertLabelledPolicy(ModelPolicy(trainer.base, seed=trainer.recipe.seed))


def _learner(key: tuple) -> tuple[Trainer, ExpertLabelledPolicy]:
    """A worker process's learner, built once per process and round."""
    if not _LEARNER or _LEARNER[0][0] != key:
        _LEARNER[:] = [(key, build_learner(key))]
    return _LEARNER[0][1]


def dagger_policy(job: tuple) -> ExpertLabelledPolicy:
    """The DAgger driver of a collection worker (one torch thread: the workers share the cores)."""
    torch.set_num_threads(1)
    return _learner(job)[1]


def run_dagger_workers(trainer: Trainer, tracks: list[str], round_: int = 1) -> None:
    """Round `round_`'s DAgger collection in `trainer.workers` processes, one episode per task, longest
    routes first; the data equal a one-process collection's (tokenbench.sim.collect_workers)."""
    episodes = trainer.recipe.dagger.episodes
    collections = [
        (trainer.dagger_dir(round_) / t, trainer.dagger_config(t, round_), episodes) for t in tracks
    ]
    collect_in_workers(collections, trainer.workers,
                       partial(dagger_policy, trainer.job(tracks[0], round_)[:6]),
                       progress=trainer.progress, desc=f"DAgger collection{trainer.round_label(round_)}")
