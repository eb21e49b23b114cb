"""Streaming inference equals a batch pass over the same frames (ring buffer, stride, start replication)."""

import dataclasses

import numpy as np
import pytest
import torch

from tokenbench.model import FrameHistory, FrameTokens, StreamingDriver, build_mllm, window_steps
from tokenbench.profiles import get_profile

PROFILE = dataclasses.replace(get_profile("smoke"), frames=3, frame_stride=2)


def test_window_steps_replicates_the_first_frame():
    assert window_steps(0, 3, 2) == [0, 0, 0]
    assert window_steps(3, 3, 2) == [0, 1, 3]
    assert window_steps(9, 3, 2) == [5, 7, 9]
    assert window_steps(4, 1, 5) == [4]
    with pytest.raises(ValueError):
        window_steps(-1, 3, 2)


def test_history_keeps_only_what_the_window_needs():
    hist = FrameHistory(frames=3, stride=2)
    assert hist.capacity == 5
    for step in range(9):
        hist.push(FrameTokens(torch.full((1, 1, 1), float(step)), torch.zeros(1, 1), torch.zeros(1, 1, 1)))
        got = hist.window().tokens.flatten().tolist()
        assert got == [float(s) for s in window_steps(step, 3, 2)]
    hist.reset()
    with pytest.raises(RuntimeError):
        hist.window()


@pytest.mark.parametrize("reducer", ["all", "tome", "storm"])
def test_step_by_step_equals_batch_pass(reducer):
    torch.manual_seed(0)
    model = build_mllm(PROFILE, reducer)
    steps = 8
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (steps, 128, 128, 3), dtype=np.uint8)
    bev = (rng.random((steps, 3, 64, 64)) < 0.3).astype(np.uint8) * 255
    speed = rng.uniform(0, 12, steps).astype(np.float32)
    instruction = "turn left at the next intersection"

    driver = StreamingDriver(model)
    driver.reset()
    streamed = np.stack([driver.step(rgb[s], bev[s], float(speed[s]), instruction) for s in range(steps)])

    with torch.inference_mode():
        frames = model.encode_frame(torch.from_numpy(rgb), torch.from_numpy(bev), torch.from_numpy(speed))
        windows = [[window_steps(s, PROFILE.frames, PROFILE.frame_stride)] for s in range(steps)]
        idx = torch.tensor(windows).reshape(steps, PROFILE.frames)
        n = PROFILE.tokens_per_frame
        batch = FrameTokens(
            frames.tokens[idx].reshape(steps, -1, frames.tokens.shape[-1]),
            frames.attn_received[idx].reshape(steps, -1),
            frames.keys[idx].reshape(steps, PROFILE.frames * n, -1),
        )
        ids, mask = model.encode_text([instruction] * steps)
        batched = model.forward_tokens(batch, ids, mask).numpy()
    np.testing.assert_allclose(streamed, batched, rtol=1e-4, atol=1e-4)
    # the driver ran the instruction without its padding (the batch pass above kept it)
    assert driver._mask.all() and driver._mask.shape[1] < mask.shape[1]

    # a reset starts a new episode: the first step again sees its own frame replicated
    driver.reset()
    again = driver.step(rgb[0], bev[0], float(speed[0]), instruction)
    np.testing.assert_allclose(again, streamed[0], rtol=1e-5, atol=1e-5)
