"""Pseudo-labels from the last-layer hook (SDPA everywhere) equal those of a fully eager pass."""

import copy

import pytest
import torch

from tokenbench.model import build_mllm
from tokenbench.model.llm import decoder_of
from tokenbench.profiles import get_profile
from tokenbench.train.pseudo_labels import LastLayerAttention, column_means, normalise_labels, pseudo_labels

P = get_profile("smoke")


def random_frames(model, batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (batch, 128, 128, 3), generator=g, dtype=torch.uint8)
    bev = (torch.rand(batch, 3, 64, 64, generator=g) < 0.3).to(torch.uint8) * 255
    return [model.encode_frame(rgb, bev, torch.full((batch,), 6.0)) for _ in range(P.frames)]


def eager_attention(model, frames, ids, mask):
    """The reference: the whole LLM in eager mode with output_attentions, last layer, heads averaged."""
    eager = copy.deepcopy(model.llm)
    eager.set_attn_implementation("eager")
    inputs = model.llm_inputs(frames, ids, mask)
    out = decoder_of(eager)(
        inputs_embeds=inputs.inputs_embeds,
        position_ids=inputs.position_ids,
        attention_mask=inputs.padding_mask,  # the literal definition: padded keys masked
        output_attentions=True,
        use_cache=False,
    )
    return out.attentions[-1].mean(dim=1), inputs


@pytest.mark.parametrize("family", ["llama", "qwen2"])
def test_hook_equals_eager_output_attentions(family, tmp_path, tiny_hf_llm):
    qwen2 = tiny_hf_llm(tmp_path / "qwen2", "qwen2", seed=1) if family == "qwen2" else None
    model = build_mllm(P, "all", llm_path=qwen2)
    assert model.llm.config._attn_implementation == "sdpa"
    frames = random_frames(model, 2)
    ids, mask = model.encode_text(["turn left at the next intersection", "go"])  # different lengths: padding
    assert not mask.all()
    with torch.no_grad():
        ref_probs, inputs = eager_attention(model, frames, ids, mask)
        with LastLayerAttention(model.llm) as hook:
            model.waypoints_from(model.llm_inputs(frames, ids, mask))
            probs = hook.head_mean_probabilities()
        k = inputs.visual_count
        valid = torch.cat([torch.ones(2, k, dtype=torch.bool), mask], dim=1)
        # every real query row agrees (padded rows are not queries: they never vote)
        torch.testing.assert_close(probs[valid], ref_probs[valid], rtol=1e-4, atol=1e-5)
        for causal in ("visible", "all"):
            expected = normalise_labels(column_means(ref_probs, valid, causal)[:, :k], "sum1")
            got = pseudo_labels(model, frames, ids, mask, causal=causal, normalise="sum1")
            assert got.shape == (2, P.frames * P.tokens_per_frame)
            torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-7)
    assert model.llm.config._attn_implementation == "sdpa"  # the hook never switched attention


def test_column_means_treat_the_causal_mask_as_stated():
    # 3 positions, uniform causal attention: row i spreads 1/(i+1) over keys 0..i
    probs = torch.tensor([[[1.0, 0, 0], [0.5, 0.5, 0], [1 / 3, 1 / 3, 1 / 3]]])
    valid = torch.ones(1, 3, dtype=torch.bool)
    literal = column_means(probs, valid, "all")
    torch.testing.assert_close(literal, torch.tensor([[11 / 18, 5 / 18, 1 / 9]]))  # biased to early keys
    visible = column_means(probs, valid, "visible")
    torch.testing.assert_close(visible, torch.tensor([[11 / 18, 5 / 12, 1 / 3]]))
    # a padded query (the last) does not vote
    masked = column_means(probs, torch.tensor([[True, True, False]]), "all")
    torch.testing.assert_close(masked, torch.tensor([[0.75, 0.25, 0.0]]))
    torch.testing.assert_close(normalise_labels(visible, "sum1").sum(), torch.tensor(1.0))
    torch.testing.assert_close(normalise_labels(visible, "mean1").mean(), torch.tensor(1.0))
    with pytest.raises(ValueError, match="causal"):
        column_means(probs, valid, "nope")


def test_pseudo_labels_need_an_all_token_model():
    model = build_mllm(P, "random")
    frames = random_frames(model, 1)
    ids, mask = model.encode_text(["go"])
    with pytest.raises(ValueError, match="all-token"):
        pseudo_labels(model, frames, ids, mask)


def test_sample_labels_batch_a_sample_set_over_a_feature_bank():
    from tokenbench.train.data import FeatureBank, SampleSet
    from tokenbench.train.pseudo_labels import sample_labels

    model = build_mllm(P, "all")
    g = torch.Generator().manual_seed(3)
    n, d = P.tokens_per_frame, model.encoder.config.dim
    frames = 6
    bank = FeatureBank(torch.randn(frames, n, d, generator=g).half(), torch.rand(frames, n, generator=g),
                       torch.randn(frames, n, model.encoder.key_dim, generator=g).half())
    texts = ["go", "turn left at the next intersection", "stop", "go on", "keep your lane"]
    ids, mask = model.encode_text(texts)
    index = torch.randint(0, frames, (len(texts), P.frames), generator=g)
    samples = SampleSet(index, torch.zeros(len(texts), 10, 2), ids, mask, texts)
    got = sample_labels(model, bank, samples, batch=2)
    assert got.shape == (len(texts), P.frames * n) and got.dtype == torch.float32
    one_by_one = torch.cat([pseudo_labels(model, bank.window(index[i:i + 1]), ids[i:i + 1], mask[i:i + 1])
                            for i in range(len(texts))])
    torch.testing.assert_close(got, one_by_one, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(got.sum(dim=1), torch.ones(len(texts)))
