"""Streaming inference: the encoder runs once per new frame into a ring buffer; nothing is recomputed.

The model sees T frames `frame_stride` policy steps apart, ending at the current step t:

    steps  t - (T-1)*s, ..., t - s, t        (s = frame_stride)

Every step needs a window ending at that step, so the buffer keeps the last (T-1)*s + 1 encoded frames
(each encoded exactly once, when it arrives) and the window picks every s-th. At the start of an episode
the missing past is the first frame, replicated (index clamped to step 0) — the same rule the training
sampler uses (`window_steps`), so step-by-step inference equals a batch pass over the same frames.

Per step: encoder on 1 frame, then reducer + projector + LLM + head on the T-frame window. The reducer
and the LLM cannot be cached across steps: the window slides (reducers select over all T frames, and
the RoPE positions of every frame shift by one slot).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import Tensor

from .encoder import FrameTokens
from .mllm import DrivingMLLM
from .text import trim_padding


def window_steps(step: int, frames: int, stride: int) -> list[int]:
    """Episode steps of the T frames seen at `step`, oldest first; before step 0 -> step 0."""
    if step < 0 or frames < 1 or stride < 1:
        raise ValueError(
            f"window_steps needs step >= 0, frames >= 1, stride >= 1; got {step}, {frames}, {stride}"
        )
    return [max(step - k * stride, 0) for k in range(frames - 1, -1, -1)]


class FrameHistory:
    """Ring buffer of encoded frames (batch 1 each) of one episode."""

    def __init__(self, frames: int, stride: int) -> None:
        self.frames, self.stride = frames, stride
        self.capacity = (frames - 1) * stride + 1
        self._buf: deque[FrameTokens] = deque(maxlen=self.capacity)
        self._count = 0  # frames pushed this episode

    def reset(self) -> None:
        self._buf.clear()
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def push(self, frame: FrameTokens) -> None:
        if frame.tokens.shape[0] != 1:
            raise ValueError(f"FrameHistory holds one episode (batch 1), got batch {frame.tokens.shape[0]}")
        self._buf.append(frame)
        self._count += 1

    def window(self) -> FrameTokens:
        """The T frames of the current step, frame-major [1, T*N, ...]."""
        if not self._buf:
            raise RuntimeError("FrameHistory.window() before any frame was pushed")
        step = self._count - 1
        first_kept = self._count - len(self._buf)  # episode step of self._buf[0]
        picks = [s - first_kept for s in window_steps(step, self.frames, self.stride)]
        return FrameTokens.cat([self._buf[i] for i in picks])


class StreamingDriver:
    """One episode at a time: `reset()`, then `step(rgb, bev, speed, instruction)` -> waypoints [10, 2].

    Inputs are numpy arrays in the simulator's layout (tokenbench.sim.spec); the instruction's tokens are
    re-encoded only when its text changes, and its right padding is dropped (`trim_padding`: exact,
    since padding comes after the position the head reads, and it lets the LLM use SDPA's causal
    kernel). Training batches and the cost step keep the profile's full text length.
    """

    def __init__(self, model: DrivingMLLM) -> None:
        self.model = model
        self.history = FrameHistory(model.profile.frames, model.profile.frame_stride)
        self._text: str | None = None
        self._ids: Tensor | None = None
        self._mask: Tensor | None = None

    @property
    def device(self) -> torch.device:
        return self.model.head.net[0].weight.device

    def reset(self) -> None:
        self.history.reset()
        self._text = None

    @torch.inference_mode()
    def step(
        self,
        rgb: np.ndarray,
        bev: np.ndarray,
        speed: float,
        instruction: str,
        generator: torch.Generator | None = None,
    ) -> np.ndarray:
        window, ids, mask = self.observe(rgb, bev, speed, instruction)
        wp = self.model.forward_tokens(window, ids, mask, generator=generator)
        return wp[0].float().cpu().numpy().astype(np.float32)

    @torch.inference_mode()
    def observe(
        self, rgb: np.ndarray, bev: np.ndarray, speed: float, instruction: str
    ) -> tuple[FrameTokens, Tensor, Tensor]:
        """Encode the new frame into the ring buffer (and the instruction if it changed); return this
        step's window [1, T*N, ...] and the trimmed text ids / mask [1, L]."""
        dev = self.device
        frame = self.model.encode_frame(
            torch.as_tensor(np.ascontiguousarray(rgb), device=dev).unsqueeze(0),
            torch.as_tensor(np.ascontiguousarray(bev), device=dev).unsqueeze(0),
            torch.tensor([float(speed)], device=dev),
        )
        self.history.push(frame)
        if instruction != self._text:
            self._ids, self._mask = trim_padding(*self.model.encode_text([instruction]))
            self._text = instruction
        return self.history.window(), self._ids, self._mask
