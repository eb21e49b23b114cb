"""Shapes and input checks of the driving MLLM's pieces (smoke profile, random weights)."""

import pytest
import torch

from tokenbench.model import FrameTokens, build_mllm
from tokenbench.model.mllm import visual_positions
from tokenbench.model.text import SentencePieceTokenizer, pad_batch, trim_padding
from tokenbench.profiles import get_profile

P = get_profile("smoke")


@pytest.fixture(scope="module")
def sensors():
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (3, 128, 128, 3), generator=g, dtype=torch.uint8)
    bev = (torch.rand(3, 3, 64, 64, generator=g) < 0.3).to(torch.uint8) * 255
    return rgb, bev, torch.tensor([0.0, 5.0, 12.0])


def test_encoder_emits_n_tokens_with_signals(sensors):
    model = build_mllm(P, "all")
    out = model.encode_frame(*sensors)
    assert out.tokens.shape == (3, 100, P.dim)
    assert out.attn_received.shape == (3, 100)
    assert out.keys.shape == (3, 100, P.dim // model.encoder.config.heads)
    # attention received = mean over queries of softmax rows: it sums to 1 over the keys of a frame
    torch.testing.assert_close(out.attn_received.sum(-1), torch.ones(3))
    assert model.encoder.tokens_per_frame == P.tokens_per_frame


def test_encoder_rejects_bad_sensor_shapes(sensors):
    model = build_mllm(P, "all")
    rgb, bev, speed = sensors
    with pytest.raises(ValueError, match="rgb must be"):
        model.encode_frame(rgb.permute(0, 3, 1, 2), bev, speed)
    with pytest.raises(ValueError, match="bev must be"):
        model.encode_frame(rgb, bev[:, :2], speed)
    with pytest.raises(ValueError, match="same batch size"):
        model.encode_frame(rgb, bev, speed[:2])


@pytest.mark.parametrize("reducer", ["all", "random", "tome", "storm", "qformer"])
def test_forward_tokens_shapes(reducer, sensors):
    model = build_mllm(P, reducer)
    frames = [model.encode_frame(*sensors) for _ in range(P.frames)]
    ids, mask = model.encode_text(["turn left at the next intersection", "follow the road", "slow down"])
    assert ids.shape == mask.shape == (3, P.text_tokens)
    wp, inputs = model.forward_tokens(
        frames, ids, mask, generator=torch.Generator().manual_seed(0), return_inputs=True
    )
    assert wp.shape == (3, 10, 2) and torch.isfinite(wp).all()
    k = P.frames * P.tokens_per_frame if reducer == "all" else P.budget
    assert inputs.visual_count == k
    assert inputs.inputs_embeds.shape == (3, k + P.text_tokens, model.hidden)
    # text positions start at T*N whatever the reducer
    assert (inputs.position_ids[:, k] == P.frames * P.tokens_per_frame).all()
    assert (inputs.read_index == k + mask.sum(1) - 1).all()


def test_forward_tokens_rejects_wrong_frame_count(sensors):
    model = build_mllm(P, "all")
    one = model.encode_frame(*sensors)
    ids, mask = model.encode_text(["a", "b", "c"])
    with pytest.raises(ValueError, match="T\\*N"):
        model.forward_tokens(one, ids, mask)
    with pytest.raises(ValueError, match="right-padded"):
        bad = mask.clone()
        bad[:, 0] = False
        model.forward_tokens([one] * P.frames, ids, bad)


def test_visual_positions_rule():
    src = torch.tensor([[5, -1, 7, -1]])
    pos = visual_positions(src, 1, 4, 200, torch.device("cpu"))
    assert pos.tolist() == [[5, 75, 7, 175]]  # (k + 0.5) * 200 / 4 where there is no source
    assert visual_positions(None, 2, 2, 10, torch.device("cpu")).tolist() == [[2, 7], [2, 7]]


def test_frame_tokens_checks_shapes():
    with pytest.raises(ValueError, match="attn_received"):
        FrameTokens(torch.zeros(1, 4, 8), torch.zeros(1, 3), torch.zeros(1, 4, 2))
    cat = FrameTokens.cat([FrameTokens(torch.zeros(1, 4, 8), torch.zeros(1, 4), torch.zeros(1, 4, 2))] * 3)
    assert cat.tokens.shape == (1, 12, 8)


def test_tokenizer_pads_truncates_and_falls_back_to_bytes():
    tok = SentencePieceTokenizer()
    ids, mask = tok.encode(["follow the road", "ünïcode 123 never seen " * 10], 40)
    assert ids.shape == (2, 40) and ids.dtype == torch.long
    assert mask[1].all() and not mask[0].all()  # second is truncated, first padded
    assert (ids[0][~mask[0]] == tok.pad_id).all()
    assert ids.max() < tok.vocab_size <= P.llm.vocab
    with pytest.raises(ValueError, match="zero tokens"):
        pad_batch([[]], 4, 0)
    with pytest.raises(TypeError):
        tok.encode("not a list", 4)


def test_trim_padding_keeps_the_longest_real_row():
    ids, mask = pad_batch([[5, 6, 7], [8]], 6, 0)
    t_ids, t_mask = trim_padding(ids, mask)
    assert t_ids.tolist() == [[5, 6, 7], [8, 0, 0]]
    assert t_mask.tolist() == [[True, True, True], [True, False, False]]
    with pytest.raises(ValueError, match="padding"):
        trim_padding(ids, torch.zeros_like(mask))
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        trim_padding(ids[:, :3], mask)


def padded_pair(reducer, sensors):
    """A smoke-profile model, a T-frame window of 2 samples and two instructions of different lengths."""
    torch.manual_seed(0)
    model = build_mllm(P, reducer).eval()
    two = [x[:2] for x in sensors]
    with torch.inference_mode():
        frames = FrameTokens.cat([model.encode_frame(*two) for _ in range(P.frames)])
    ids, mask = model.encode_text(["turn left at the next intersection", "stop"])
    assert not mask.all()  # the profile's text length leaves padding to drop
    return model, frames, ids, mask


@pytest.mark.parametrize("reducer", ["all", "random", "qformer", "storm"])
def test_trimmed_text_gives_the_padded_waypoints(reducer, sensors):
    """Dropping the text padding (what the streaming driver does) changes nothing but float noise."""
    model, frames, ids, mask = padded_pair(reducer, sensors)
    with torch.inference_mode():
        g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
        padded = model.forward_tokens(frames, ids, mask, generator=g1)
        trimmed = model.forward_tokens(frames, *trim_padding(ids, mask), generator=g2)
    torch.testing.assert_close(trimmed, padded, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("reducer", ["all", "storm"])
def test_right_padding_needs_no_attention_mask(reducer, sensors):
    """Run with the padding masked (the literal definition) or not (what the model does): the hidden
    states at every real position, and so the waypoints, are the same."""
    from tokenbench.model.llm import run_decoder

    model, frames, ids, mask = padded_pair(reducer, sensors)
    with torch.inference_mode():
        inputs = model.llm_inputs(frames, ids, mask)
        assert inputs.attention_mask.all() and not inputs.padding_mask.all()
        args = (model.llm, inputs.inputs_embeds, inputs.position_ids)
        masked, unmasked = run_decoder(*args, inputs.padding_mask), run_decoder(*args, inputs.attention_mask)
    real = inputs.padding_mask.bool()
    torch.testing.assert_close(unmasked[real], masked[real], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(unmasked[~real], masked[~real])  # only the unread padded rows differ


def test_example_inputs_run_one_streaming_step():
    model = build_mllm(P, "storm")
    inputs = model.example_inputs(batch=2)
    assert inputs["history"].tokens.shape == (2, (P.frames - 1) * P.tokens_per_frame, P.dim)
    with torch.inference_mode():
        wp = model.stream_step(**inputs)
    assert wp.shape == (2, 10, 2)


def test_encoder_and_llm_are_frozen():
    model = build_mllm(P, "storm")
    assert not any(p.requires_grad for p in model.encoder.parameters())
    assert not any(p.requires_grad for p in model.llm.parameters())
    assert model.llm.config._attn_implementation == "sdpa"


@pytest.mark.parametrize("reducer", ["random", "tome", "qformer"])
def test_text_read_out_sees_the_reduced_visual_tokens(reducer, sensors):
    """Reduced-token positions jump (source indices); the waypoints must still depend on the visual tokens
    (transformers reads jumping position_ids without a mask as packed sequences and blocks attention)."""
    model = build_mllm(P, reducer)
    frames = [model.encode_frame(*sensors) for _ in range(P.frames)]
    ids, mask = model.encode_text(["follow the road"] * 3)
    with torch.no_grad():
        wp, inputs = model.forward_tokens(
            frames, ids, mask, generator=torch.Generator().manual_seed(0), return_inputs=True
        )
        assert (inputs.position_ids.diff(dim=1) != 1).any()  # the positions do jump
        g = torch.Generator().manual_seed(1)
        other = [
            FrameTokens(torch.randn(f.tokens.shape, generator=g), f.attn_received, f.keys) for f in frames
        ]
        wp2 = model.forward_tokens(other, ids, mask, generator=torch.Generator().manual_seed(0))
    assert (wp - wp2).abs().max() > 1e-4
