"""Config hashes of the training stages: what each checkpoint depends on, and nothing more.

    encoder    geometry (D, grid) + encoder architecture + data / encoder recipe + seed
    behaviour cloning  encoder hash + frames, stride, text length + LLM identity + tokenizer + all-token
               recipe
    all-token  behaviour-cloning hash + DAgger recipe (the same as behaviour cloning's with no DAgger);
               with several rounds, round r = round r-1's hash + the per-round recipe + r
    adapt      all-token hash + reducer id + budget + adaptation recipe (+ pseudo-label recipe for the
               reducers whose train_signals include pseudo_labels; + the reducer's `training_key()`,
               e.g. SToRM's score_scale, when it is not empty)
    (all-token with a DAgger round, and adapt: + the batch balancing, when it is not "none")
    (every stage-2 and stage-3 hash: + the waypoint loss's lateral weight, when it is not 1)
    (all-token, and so adapt, of a training replicate S > 0: + S; the rounds before the last are shared)

So changing the adaptation recipe invalidates stage 3 only, and a stale checkpoint is refused rather
than silently reused (tokenbench.train.checkpoints.check_hash).
"""

from __future__ import annotations

import dataclasses

import reducers
from tokenbench.model.build import encoder_config, tokenizer_digest
from tokenbench.model.llm import llm_identity
from tokenbench.model.mllm import DrivingMLLM
from tokenbench.profiles import Profile
from tokenbench.sim.dataset import config_hash
from tokenbench.sim.instructions import NAVIGATOR_VERSION

from .recipe import Recipe


def encoder_hash(profile: Profile, recipe: Recipe) -> str:
    return config_hash(
        {
            "stage": "encoder",
            "dim": profile.dim,
            "grid": list(profile.grid),
            "N": profile.tokens_per_frame,
            "arch": dataclasses.asdict(encoder_config(profile)),
            "recipe": dataclasses.asdict(recipe.encoder),
            "bev_weight": recipe.encoder_bev_weight,
            "data": data_key(recipe),
            "seed": recipe.seed,
        }
    )


def data_key(recipe: Recipe) -> dict:
    """The data recipe; `variants` only when there are any (checkpoints from before it keep their hashes);
    the navigator's version (what the episodes' instructions say; tokenbench.sim.instructions)."""
    out = dataclasses.asdict(recipe.data)
    if not out["variants"]:
        del out["variants"]
    out["navigator"] = NAVIGATOR_VERSION
    return out


def behaviour_cloning_hash(model: DrivingMLLM, recipe: Recipe) -> str:
    """The all-token model trained on the expert's episodes only (stage 2 before its DAgger round)."""
    p = model.profile
    return config_hash(
        {
            "stage": "all-token",
            "encoder": encoder_hash(p, recipe),
            "frames": p.frames,
            "frame_stride": p.frame_stride,
            "text_tokens": p.text_tokens,
            "llm": llm_identity(model.llm),
            "llm_tag": model.llm_tag,
            "tokenizer": tokenizer_digest(model.tokenizer),
            "recipe": dataclasses.asdict(recipe.all_token),
            "data": data_key(recipe),
            "seed": recipe.seed,
        }
        | loss_key(recipe)
    )


def all_token_hash(model: DrivingMLLM, recipe: Recipe) -> str:
    """The frozen all-token model every reducer builds on (after the last DAgger round, if any); for a
    training replicate S > 0 the recipe's own hash + S (its last round refitted with seed + S)."""
    if not uses_dagger(recipe):
        check_replicable(recipe)
        return behaviour_cloning_hash(model, recipe)
    own = dagger_round_hash(model, recipe, recipe.dagger.rounds)
    return own if not recipe.replicate else config_hash({"replicate_of": own, "replicate": recipe.replicate})


def check_replicable(recipe: Recipe) -> None:
    """A replicate refits the last DAgger round from the round before it; without DAgger there is none."""
    if recipe.replicate and not uses_dagger(recipe):
        raise ValueError(
            f"training replicate {recipe.replicate}: a replicate refits the last DAgger round, and this "
            "recipe has no DAgger round (dagger.episodes = 0)"
        )


def dagger_round_hash(model: DrivingMLLM, recipe: Recipe, round_: int) -> str:
    """The all-token model after DAgger round `round_` (1-based; 0 = behaviour cloning).

    Round r depends on round r-1 and the per-round recipe, not on how many rounds follow: so round 1 of
    a two-round recipe is the one-round recipe's all-token model (the same hash), and checkpoints from
    before `rounds` existed keep their hashes.
    """
    if round_ == 0:
        return behaviour_cloning_hash(model, recipe)
    per_round = dataclasses.asdict(recipe.dagger)
    del per_round["rounds"]
    previous = (
        {"behaviour_cloning": behaviour_cloning_hash(model, recipe)}
        if round_ == 1
        else {"previous": dagger_round_hash(model, recipe, round_ - 1), "round": round_}
    )
    return config_hash(
        {"stage": "dagger", **previous, "dagger": per_round} | balance_key(recipe) | loss_key(recipe)
    )


def uses_dagger(recipe: Recipe) -> bool:
    return recipe.dagger.episodes > 0


def needs_pseudo_labels(reducer: reducers.Reducer) -> bool:
    return "pseudo_labels" in reducer.required_signals(training=True)


# Bumped when the stage-3 harness changes what a checkpoint means (2: explicit attention mask, so
# transformers never treats reduced-token positions as packed sequences).
ADAPT_VERSION = 2


def adapt_hash(model: DrivingMLLM, recipe: Recipe) -> str:
    red = model.reducer
    return config_hash(
        {
            "version": ADAPT_VERSION,
            "stage": "adapt",
            "all_token": all_token_hash(model, recipe),
            "reducer": red.id,
            "budget": red.budget,
            "recipe": dataclasses.asdict(recipe.adapt),
            "samples": recipe.adapt_samples,
            "pseudo": dataclasses.asdict(recipe.pseudo) if needs_pseudo_labels(red) else None,
        }
        | reducer_key(red)
        | balance_key(recipe)
        | loss_key(recipe)
    )


def reducer_key(red: reducers.Reducer) -> dict:
    """The reducer's own training-relevant hyperparameters (`Reducer.training_key`), hashed only when
    there are any: reducers without such choices keep their hashes."""
    key = red.training_key()
    return {"reducer_hparams": key} if key else {}


def loss_key(recipe: Recipe) -> dict:
    """The waypoint loss's lateral weight, stage 2's loss and its keyframe weights, each hashed only when
    it is not the plain l1's (1, "l1", weight 1), so that checkpoints trained before the fields existed
    keep their hashes."""
    key = {} if recipe.lateral_weight == 1.0 else {"lateral_weight": recipe.lateral_weight}
    key |= {} if recipe.all_token_loss == "l1" else {"all_token_loss": recipe.all_token_loss}
    if recipe.keyframe_weight != 1.0:
        key["keyframe"] = {"weight": recipe.keyframe_weight, "ratio": recipe.keyframe_ratio}
    return key


def balance_key(recipe: Recipe) -> dict:
    """The batch balancing, hashed only when it is not the uniform "none": checkpoints trained before
    the option existed (uniform batches) keep their hashes."""
    return {} if recipe.balance == "none" else {"balance": recipe.balance}
