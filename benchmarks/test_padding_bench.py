"""What the instruction's right padding costs, and the two ways we keep it out of the LLM's way.

    .venv/bin/pytest benchmarks/test_padding_bench.py -s

Default profile, 1 thread, timed interleaved in one process (`tokenbench.cost.timing.paired_timing`, so
the ratio is stable on a shared VM where absolute times are not; docs cost-measurement §5):

  * inference (the all-token step's reducer + projector + LLM + head): the text padded to the profile's
    48 positions and run with the literal padding mask (what the streaming driver did before) against
    the padding dropped (`trim_padding`, what it does now);
  * training (one stage-2 step of the all-token model, batch 16 of mixed instruction lengths, forward +
    backward): the padding mask (`LLMInputs.padding_mask`, before) against the all-ones mask
    (`LLMInputs.attention_mask`, now). Both give the same outputs at every real position (tested in
    tests/model/test_model_shapes.py); only the time differs.

Each gate asserts the new way is not slower (ratio old / new >= 1); the measured ratios are printed and
quoted in docs/model.md.
"""

from __future__ import annotations

import pytest
import torch

PROFILE = "default"
TEXTS = ["turn left at the next intersection", "follow the road", "change to the right lane now", "stop"]


@pytest.fixture(scope="module")
def setup():
    from tokenbench.model import FrameTokens, build_mllm

    torch.set_num_threads(1)
    model = build_mllm(PROFILE, "all")
    ex = model.example_inputs(batch=16)
    with torch.no_grad():
        new = model.encode_frame(ex["rgb"], ex["bev"], ex["speed"])
    frames = FrameTokens.cat([ex["history"], new])
    return model, frames


def _report(name, paired):
    print(f"\n{name}: old / new = {paired.ratio:.3f} (spread {paired.spread[0]:.3f}-{paired.spread[1]:.3f}; "
          f"old {1e3 * paired.a[-1].median:.1f} ms, new {1e3 * paired.b[-1].median:.1f} ms)")
    assert paired.ratio >= 1.0, f"{name}: the new way is slower ({paired.ratio:.3f})"


def test_inference_trimmed_text_vs_padded_and_masked(setup):
    from tokenbench.cost.timing import paired_timing
    from tokenbench.model import FrameTokens
    from tokenbench.model.llm import run_decoder
    from tokenbench.model.text import trim_padding

    model, frames = setup
    model.eval()
    one = FrameTokens(frames.tokens[:1], frames.attn_received[:1], frames.keys[:1])
    ids, mask = model.encode_text(["follow the road and keep your lane"])
    trimmed = trim_padding(ids, mask)

    def padded_masked():
        with torch.inference_mode():
            inputs = model.llm_inputs(one, ids, mask)
            hidden = run_decoder(model.llm, inputs.inputs_embeds, inputs.position_ids, inputs.padding_mask)
            model.head(hidden[0, inputs.read_index])

    def trimmed_step():
        with torch.inference_mode():
            model.forward_tokens(one, *trimmed)

    _report("all-token step, padded + masked / trimmed",
            paired_timing(padded_masked, trimmed_step, warmup=3, iters=20, repeats=3))


def test_training_step_all_ones_mask_vs_padding_mask(setup):
    from tokenbench.cost.timing import paired_timing
    from tokenbench.model.llm import run_decoder

    model, frames = setup
    model.train()
    for p in model.llm.parameters():
        p.requires_grad_(True)
    ids, mask = model.encode_text(TEXTS * 4)

    def step(masked: bool):
        inputs = model.llm_inputs(frames, ids, mask)
        hidden = run_decoder(model.llm, inputs.inputs_embeds, inputs.position_ids,
                             inputs.padding_mask if masked else inputs.attention_mask)
        read = hidden[torch.arange(hidden.shape[0]), inputs.read_index]
        model.head(read).abs().mean().backward()
        model.zero_grad(set_to_none=True)

    _report("stage-2 training step (batch 16), padding mask / all-ones mask",
            paired_timing(lambda: step(True), lambda: step(False), warmup=2, iters=6, repeats=3))
