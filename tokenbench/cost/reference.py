"""A small reference composition of real parts that follows the cost protocol of `tokenbench.cost.pipeline`.

It is NOT the tokenbench driving MLLM (that is `tokenbench.model.build_mllm`); it exists so that the cost
tooling can be tested and benchmarked on an honest end-to-end step built from real components before,
and independently of, the model: a strided-conv frame encoder, a registered reducer from `reducers`, a
Linear projector, a randomly initialised HF `LlamaForCausalLM` sized by the profile's `llm` config, and
an MLP waypoint head. Every number measured on it is labelled "reference composition".

One step (batch B, profile geometry T frames of N = Hg*Wg tokens of width D, L instruction tokens):

    rgb [B, 3, H, W] --encoder--> new frame tokens [B, N, D]
    [history (T-1 frames, a fixed buffer standing in for the streaming cache) ; new frame] [B, T*N, D]
      --reducer--> [B, K, D] (K = budget, or T*N for `all`) --projector--> [B, K, h]
    [visual ; instruction embeddings [B, L, h]] --LLM decoder (one prefill)--> last hidden [B, h]
      --head--> waypoints [B, WAYPOINTS, 2]
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

import reducers

from ..profiles import Profile
from ..sim.spec import SENSORS, WAYPOINTS


class ConvFrameEncoder(nn.Module):
    """rgb [B, 3, H, W] -> tokens [B, Hg*Wg, D]: two strided convs, then adaptive pooling to the grid."""

    def __init__(self, dim: int, grid: tuple[int, int]) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(3, dim // 2, kernel_size=4, stride=4), nn.GELU(),
            nn.Conv2d(dim // 2, dim, kernel_size=3, stride=3), nn.GELU(),
        )
        self.pool = nn.AdaptiveAvgPool2d(grid)

    def forward(self, rgb: Tensor) -> Tensor:
        return self.pool(self.convs(rgb)).flatten(2).transpose(1, 2)


class ReferenceStep(nn.Module):
    """Encoder + reducer + projector + LLM + head; `forward(rgb, instruction_ids)` is one step."""

    def __init__(self, profile: Profile, reducer: str = "all", budget: int | None = None,
                 attn_implementation: str = "sdpa", seed: int = 0) -> None:
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        torch.manual_seed(seed)
        budget = profile.budget if budget is None else budget
        total = profile.frames * profile.tokens_per_frame
        if not 1 <= budget <= total:
            raise ValueError(f"budget must be in [1, T*N = {total}] for profile {profile.name!r}, "
                             f"got {budget}")
        self.profile = profile
        llm_cfg = profile.llm
        self.encoder = ConvFrameEncoder(profile.dim, profile.grid)
        self.reducer = reducers.create(reducer, budget=budget, dim=profile.dim, frames=profile.frames,
                                       tokens_per_frame=profile.tokens_per_frame, text_dim=llm_cfg.hidden)
        self.projector = nn.Linear(profile.dim, llm_cfg.hidden)
        config = LlamaConfig(hidden_size=llm_cfg.hidden, num_hidden_layers=llm_cfg.layers,
                             num_attention_heads=llm_cfg.heads, num_key_value_heads=llm_cfg.kv_heads,
                             intermediate_size=llm_cfg.intermediate, vocab_size=llm_cfg.vocab,
                             max_position_embeddings=llm_cfg.max_positions)
        config._attn_implementation = attn_implementation
        self.llm = LlamaForCausalLM(config)
        self.head = nn.Sequential(nn.Linear(llm_cfg.hidden, llm_cfg.hidden), nn.GELU(),
                                  nn.Linear(llm_cfg.hidden, WAYPOINTS * 2))
        history = torch.randn(1, (profile.frames - 1) * profile.tokens_per_frame, profile.dim)
        self.register_buffer("history", history, persistent=False)
        self.eval()

    def example_inputs(self, batch: int = 1) -> tuple[Tensor, Tensor]:
        g = torch.Generator().manual_seed(1)
        h, w, _ = SENSORS.rgb_shape
        rgb = torch.rand(batch, 3, h, w, generator=g)
        ids = torch.randint(0, self.llm.config.vocab_size, (batch, self.profile.text_tokens), generator=g)
        return rgb, ids

    def forward(self, rgb: Tensor, instruction_ids: Tensor) -> Tensor:
        b = rgb.shape[0]
        frame = self.encoder(rgb)
        tokens = torch.cat([self.history.expand(b, -1, -1), frame], dim=1)
        text = self.llm.get_input_embeddings()(instruction_ids)
        ctx = reducers.Context(
            T=self.profile.frames, N=self.profile.tokens_per_frame, grid=self.profile.grid,
            text_embeds=text, text_mask=torch.ones(instruction_ids.shape, dtype=torch.bool),
            generator=torch.Generator().manual_seed(0) if self.reducer.stochastic else None,
        )
        visual = self.projector(self.reducer(tokens, ctx))
        hidden = self.llm.model(inputs_embeds=torch.cat([visual, text], dim=1)).last_hidden_state
        return self.head(hidden[:, -1]).view(b, WAYPOINTS, 2)
