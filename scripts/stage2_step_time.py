"""Time one stage-2 training step of the all-token model for the base and the large proxy LLM.

Why: stage 2's fits are most of `tokenbench train`'s time, and the large proxy LLM (`--llm-size large`,
the stand-in for the paper's larger scale) is offered but not trained for the default profile; this
measures what a step costs on this machine. A step is what stage 2 runs per batch
(tokenbench/train/objective.py: forward over all T*N visual tokens + the instruction, l1 waypoint loss,
backward through LLM, projector and head), here on random encoder features and an instruction of 20
real tokens padded to the profile's text length, as stage 2's batches are (the shapes, not the values,
set the time). Prints the median over `--repeats` timed steps after one warm-up, and the time of the
stage-2 fits the profile's recipe implies (behaviour cloning + every DAgger round; not the collections
nor stages 0, 1, 3).

    python scripts/stage2_step_time.py [--profile default] [--threads 2] [--repeats 5] [--ops] [--compile]

`--ops` also prints torch.profiler's table of one base-LLM step (self CPU time by operator).
`--compile` also times the base LLM with each decoder layer under `torch.compile` (inductor) against
eager, their steps interleaved: what compiling, which changes no step of the recipe, would save stage 2.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from tokenbench.model.build import build_mllm
from tokenbench.model.encoder import FrameTokens
from tokenbench.model.llm import decoder_of
from tokenbench.model.mllm import DrivingMLLM
from tokenbench.profiles import get_profile
from tokenbench.train.recipe import Recipe


def stage2_model(profile: str, llm_size: str, compiled: bool = False) -> DrivingMLLM:
    """The all-token model as stage 2 trains it (LLM unfrozen); `compiled`: each decoder layer under
    torch.compile (run_decoder calls the inner decoder, so the layers, not the CausalLM wrapper)."""
    torch.manual_seed(0)
    model = build_mllm(profile, "all", llm_size=llm_size)
    for p in model.llm.parameters():
        p.requires_grad_(True)
    model.train()
    if compiled:
        for layer in decoder_of(model.llm).layers:
            layer.compile(dynamic=False)
    return model


def stage2_batch(model: DrivingMLLM, batch: int) -> tuple[FrameTokens, torch.Tensor, torch.Tensor]:
    """Random encoder features for all T*N tokens and an instruction of 20 real tokens, padded."""
    prof = model.profile
    tokens = prof.total_tokens
    frames = FrameTokens(
        torch.randn(batch, tokens, prof.dim),
        torch.rand(batch, tokens),
        torch.randn(batch, tokens, model.encoder.key_dim),
    )
    ids = torch.randint(3, model.tokenizer.vocab_size, (batch, prof.text_tokens))
    mask = torch.zeros(batch, prof.text_tokens, dtype=torch.bool)
    mask[:, :20] = True
    return frames, ids, mask


def timed_step(model: DrivingMLLM, inputs: tuple, seed: int) -> float:
    """Wall seconds of one forward + l1 loss + backward."""
    start = time.perf_counter()
    wp = model.forward_tokens(*inputs, generator=torch.Generator().manual_seed(seed))
    wp.abs().mean().backward()
    model.zero_grad(set_to_none=True)
    return time.perf_counter() - start


def step_seconds(profile: str, llm_size: str, batch: int, repeats: int, ops: bool = False) -> float:
    """Median wall seconds of one forward + backward over a batch of all-token samples (`ops`: print
    torch.profiler's operator table of one more step)."""
    model = stage2_model(profile, llm_size)
    inputs = stage2_batch(model, batch)
    timed_step(model, inputs, 0)  # warm-up
    times = [timed_step(model, inputs, i) for i in range(1, repeats + 1)]
    if ops:
        with torch.profiler.profile() as profiler:
            wp = model.forward_tokens(*inputs, generator=torch.Generator().manual_seed(0))
            wp.abs().mean().backward()
        print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
    return statistics.median(times)


def compiled_ratio(profile: str, batch: int, repeats: int) -> tuple[float, float, float]:
    """(eager median s, compiled median s, median of the per-pair compiled / eager ratios), the two models'
    steps interleaved on one batch so that the shared machine's drift falls on both alike."""
    eager, compiled = stage2_model(profile, "base"), stage2_model(profile, "base", compiled=True)
    inputs = stage2_batch(eager, batch)
    timed_step(eager, inputs, 0)
    print(f"  first (compiling) step {timed_step(compiled, inputs, 0):.1f} s")
    pairs = [(timed_step(eager, inputs, i), timed_step(compiled, inputs, i)) for i in range(1, repeats + 1)]
    return (statistics.median(e for e, _ in pairs), statistics.median(c for _, c in pairs),
            statistics.median(c / e for e, c in pairs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="default")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ops", action="store_true", help="print the operator table of a base-LLM step")
    ap.add_argument("--compile", action="store_true", help="also time the base LLM compiled against eager")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    recipe = Recipe.for_profile(get_profile(args.profile))
    steps = recipe.all_token.steps + recipe.dagger.rounds * recipe.dagger.optim.steps
    batch = recipe.all_token.batch
    print(f"profile {args.profile}: stage-2 steps {steps} (batch {batch}), {args.threads} threads")
    base = None
    for size in ("base", "large"):
        sec = step_seconds(args.profile, size, batch, args.repeats, ops=args.ops and size == "base")
        base = base or sec
        print(
            f"{size:5s} proxy LLM: {sec:.3f} s per step ({sec / base:.2f}x base); "
            f"stage-2 fits {steps * sec / 60:.0f} min"
        )
    if args.compile:
        eager, compiled, ratio = compiled_ratio(args.profile, batch, args.repeats)
        print(f"base  proxy LLM, compiled: {compiled:.3f} s per step against {eager:.3f} eager, interleaved "
              f"(median ratio {ratio:.2f}x eager); stage-2 fits {steps * compiled / 60:.0f} min against "
              f"{steps * eager / 60:.0f}")


if __name__ == "__main__":
    main()
