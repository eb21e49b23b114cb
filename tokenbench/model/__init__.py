"""The shared driving MLLM: encoder -> reducer -> projector -> LLM -> waypoint head (SToRM §III).

    from tokenbench.model import build_mllm
    model = build_mllm("default", reducer="storm", budget=120)   # random init; trained weights:
    # tokenbench.train.loading.load_mllm("default", reducer="storm", budget=120, weights=DIR)
    frame = model.encode_frame(rgb, bev, speed)              # FrameTokens [B, N, ...]
    wp = model.forward_tokens(frames, text_ids, text_mask)    # [B, 10, 2]
    wp = model.stream_step(**model.example_inputs())          # one streaming step

Files: encoder.py, text.py, llm.py, projector.py, head.py, mllm.py, stream.py, build.py.
"""

from .build import build_mllm
from .encoder import DrivingEncoder, EncoderConfig, FrameTokens
from .mllm import DrivingMLLM
from .stream import FrameHistory, StreamingDriver, window_steps

__all__ = [
    "DrivingEncoder",
    "DrivingMLLM",
    "EncoderConfig",
    "FrameHistory",
    "FrameTokens",
    "StreamingDriver",
    "build_mllm",
    "window_steps",
]
