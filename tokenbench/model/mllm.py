"""DrivingMLLM: the shared end-to-end driving MLLM every reducer is plugged into (SToRM §III, Fig. 1).

    per frame:  encoder(rgb, bev, speed)             -> FrameTokens  tokens [B, N, D] (+ signals)
    T frames:   concatenated frame-major (oldest first) tokens [B, T*N, D]
    reducer:    reducers.create(id, budget, ...)      -> [B, K, D]   (K = budget, or T*N for `all`)
    projector:  2-layer MLP                           -> [B, K, H]
    LLM input:  [visual (K) ; instruction text (L)]   -> [B, K+L, H]   text = LLM's own embeddings
    LLM:        frozen HF decoder (SDPA)               -> hidden [B, K+L, H]
    head:       2-layer MLP on the hidden state at the last real text token -> waypoints [B, 10, 2]

Choices where the paper is silent (docs storm-notes "Where the paper is silent"):
* Order: visual tokens first, then the instruction (LLaVA's image-then-prompt order), so under the
  causal mask every text position sees every visual token.
* Read-out: the waypoint head reads the hidden state at the last real instruction token, the one
  position that has attended to the whole input (LMDrive reads the last token of each frame; we have
  one prediction per step).
* Positions (RoPE position_ids): a visual output token gets the position of its source token,
  `ctx.source_index` (0 .. T*N-1), so reduced tokens keep the temporal/spatial positions the all-token
  model was trained with; outputs without a single source (learned queries, source_index = -1) get
  evenly spread positions over the visual span (k + 0.5) * T*N / K. Text starts at position T*N in
  every model, reduced or not.

No method-specific branches: the context is filled from what the encoder, text and caller provide, and
each reducer takes the signals it declared (`reducer.signals`, `reducer.train_signals`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

import reducers
from tokenbench.profiles import Profile

from .encoder import DrivingEncoder, FrameTokens
from .head import WaypointHead
from .llm import run_decoder
from .projector import Projector
from .text import TextTokenizer, trim_padding


@dataclass
class LLMInputs:
    inputs_embeds: Tensor  # [B, K+L, H]
    position_ids: Tensor  # [B, K+L] long
    read_index: Tensor  # [B] long: the position the waypoint head reads
    visual_count: int  # K
    text_mask: Tensor  # [B, L] bool
    ctx: reducers.Context

    @property
    def padding_mask(self) -> Tensor:
        """[B, K+L] long: 1 on the visual tokens and the real text tokens, 0 on the text padding."""
        mask = self.text_mask
        ones = torch.ones(mask.shape[0], self.visual_count, dtype=torch.long, device=mask.device)
        return torch.cat([ones, mask.long()], dim=1)

    @property
    def attention_mask(self) -> Tensor:
        """[B, K+L] long, all ones: the mask the LLM is run with.

        The padding is masking nothing that matters: it is on the right, so under the causal mask no real
        position attends to it, and nothing reads a padded position (the head reads the last real token;
        the pseudo-labels drop padded query rows). The outputs at real positions are therefore the
        same with or without a padding mask, and without one transformers can use SDPA's causal kernel
        instead of a materialised 4-D mask (a batch-16 training step of the all-token model about 1.28x
        faster on one core: benchmarks/test_padding_bench.py).
        """
        b, length = self.text_mask.shape
        return torch.ones(b, self.visual_count + length, dtype=torch.long, device=self.text_mask.device)


def visual_positions(
    source_index: Tensor | None, batch: int, count: int, total: int, device: torch.device
) -> Tensor:
    """RoPE positions of the K visual outputs: their source index, or evenly spread where there is none."""
    spread = ((torch.arange(count, device=device, dtype=torch.float64) + 0.5) * total / count).long()
    spread = spread.clamp_(0, total - 1).expand(batch, count)
    if source_index is None:
        return spread.clone()
    if tuple(source_index.shape) != (batch, count):
        raise RuntimeError(
            f"ctx.source_index has shape {tuple(source_index.shape)}, expected {(batch, count)}"
        )
    src = source_index.to(device=device, dtype=torch.long)
    return torch.where(src >= 0, src, spread)


class DrivingMLLM(nn.Module):
    """See the module docstring. Submodules: encoder, reducer, projector, llm, head."""

    def __init__(
        self,
        profile: Profile,
        encoder: DrivingEncoder,
        reducer: reducers.Reducer,
        projector: Projector,
        llm: nn.Module,
        head: WaypointHead,
        tokenizer: TextTokenizer,
    ) -> None:
        super().__init__()
        self.profile = profile
        self.encoder = encoder
        self.reducer = reducer
        self.projector = projector
        self.llm = llm
        self.head = head
        self.tokenizer = tokenizer
        if encoder.tokens_per_frame != profile.tokens_per_frame:
            raise ValueError(
                f"encoder emits {encoder.tokens_per_frame} tokens per frame, profile says "
                f"{profile.tokens_per_frame}"
            )
        vocab = llm.get_input_embeddings().num_embeddings
        if tokenizer.vocab_size > vocab:
            raise ValueError(
                f"the tokenizer has {tokenizer.vocab_size} ids but the LLM's embedding table only "
                f"{vocab}; use an LLM whose vocabulary covers it (or its own tokenizer)"
            )

    # ------------------------------------------------------------------ geometry
    @property
    def frames(self) -> int:
        return self.profile.frames

    @property
    def tokens_per_frame(self) -> int:
        return self.profile.tokens_per_frame

    @property
    def hidden(self) -> int:
        return int(self.llm.config.hidden_size)

    # ------------------------------------------------------------------ pieces
    def encode_frame(self, rgb: Tensor, bev: Tensor, speed: Tensor) -> FrameTokens:
        """One step: rgb [B,128,128,3] uint8, bev [B,3,64,64] uint8, speed [B] -> FrameTokens [B,N,...]."""
        return self.encoder(rgb, bev, speed)

    def encode_text(self, instructions: Sequence[str]) -> tuple[Tensor, Tensor]:
        """Instruction strings -> (ids [B, L] long, mask [B, L] bool), L = profile.text_tokens."""
        ids, mask = self.tokenizer.encode(list(instructions), self.profile.text_tokens)
        device = self.head.net[0].weight.device
        return ids.to(device), mask.to(device)

    def context(
        self,
        frames: FrameTokens,
        text_embeds: Tensor,
        text_mask: Tensor,
        generator: torch.Generator | None = None,
        pseudo_labels: Tensor | None = None,
    ) -> reducers.Context:
        budget = self.reducer.budget if self.reducer.keeps_count else None
        return reducers.Context(
            T=self.frames,
            N=self.tokens_per_frame,
            grid=tuple(self.profile.grid),
            budget=budget,
            text_embeds=text_embeds,
            text_mask=text_mask,
            attn_received=frames.attn_received,
            keys=frames.keys,
            generator=generator,
            pseudo_labels=pseudo_labels,
            training=self.reducer.training,
        )

    def llm_inputs(
        self,
        frames: FrameTokens | Sequence[FrameTokens],
        text_ids: Tensor,
        text_mask: Tensor,
        *,
        generator: torch.Generator | None = None,
        pseudo_labels: Tensor | None = None,
    ) -> LLMInputs:
        """Reduce, project and assemble [visual ; text] with positions and the read-out index."""
        if not isinstance(frames, FrameTokens):
            frames = FrameTokens.cat(list(frames))
        b, tn, _ = frames.tokens.shape
        if tn != self.frames * self.tokens_per_frame:
            raise ValueError(
                f"frames carry {tn} tokens, the model needs T*N = {self.frames}*{self.tokens_per_frame}"
                f" = {self.frames * self.tokens_per_frame} (frame-major, oldest first)"
            )
        if text_ids.dim() != 2 or text_ids.shape[0] != b or tuple(text_mask.shape) != tuple(text_ids.shape):
            raise ValueError(
                f"text_ids / text_mask must both be [B={b}, L], got {tuple(text_ids.shape)} and "
                f"{tuple(text_mask.shape)}"
            )
        text_mask = text_mask.bool()
        lengths = text_mask.sum(dim=1)
        if (lengths < 1).any() or (text_mask.long().diff(dim=1) > 0).any():
            raise ValueError("text_mask must be right-padded (True then False) with >= 1 real token per row")
        text_embeds = self.llm.get_input_embeddings()(text_ids)  # [B, L, H]
        ctx = self.context(frames, text_embeds, text_mask, generator, pseudo_labels)
        visual = self.reducer(frames.tokens, ctx)  # [B, K, D]
        k = visual.shape[1]
        device = visual.device
        vis_pos = visual_positions(ctx.source_index, b, k, tn, device)
        text_pos = (tn + torch.arange(text_ids.shape[1], device=device)).expand(b, -1)
        embeds = torch.cat([self.projector(visual), text_embeds.to(visual.dtype)], dim=1)
        return LLMInputs(
            inputs_embeds=embeds,
            position_ids=torch.cat([vis_pos, text_pos], dim=1),
            read_index=k + lengths - 1,
            visual_count=k,
            text_mask=text_mask,
            ctx=ctx,
        )

    def waypoints_from(self, inputs: LLMInputs) -> Tensor:
        hidden = run_decoder(self.llm, inputs.inputs_embeds, inputs.position_ids, inputs.attention_mask)
        read = hidden[torch.arange(hidden.shape[0], device=hidden.device), inputs.read_index]  # [B, H]
        return self.head(read)

    def forward_tokens(
        self,
        frames: FrameTokens | Sequence[FrameTokens],
        text_ids: Tensor,
        text_mask: Tensor,
        *,
        generator: torch.Generator | None = None,
        pseudo_labels: Tensor | None = None,
        return_inputs: bool = False,
    ) -> Tensor | tuple[Tensor, LLMInputs]:
        """T frames (a FrameTokens [B, T*N, ...] or a list of T [B, N, ...]) + text -> waypoints [B,10,2]."""
        inputs = self.llm_inputs(
            frames, text_ids, text_mask, generator=generator, pseudo_labels=pseudo_labels
        )
        wp = self.waypoints_from(inputs)
        return (wp, inputs) if return_inputs else wp

    def forward(self, frames: FrameTokens, text_ids: Tensor, text_mask: Tensor, **kwargs) -> Tensor:
        return self.forward_tokens(frames, text_ids, text_mask, **kwargs)

    # ------------------------------------------------------------------ one streaming step
    def stream_step(
        self,
        rgb: Tensor,
        bev: Tensor,
        speed: Tensor,
        history: FrameTokens,
        text_ids: Tensor,
        text_mask: Tensor,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One end-to-end step as the agent runs it: encode the new frame, append it to the T-1 buffered
        frames `history` [B, (T-1)*N, ...], predict waypoints [B, 10, 2]."""
        new = self.encode_frame(rgb, bev, speed)
        frames = FrameTokens.cat([history, new]) if self.frames > 1 else new
        return self.forward_tokens(frames, text_ids, text_mask, generator=generator)

    def example_inputs(self, batch: int = 1) -> dict:
        """Inputs of one streaming step: `model.stream_step(**model.example_inputs())`.

        A new frame (rgb, bev, speed), a filled ring buffer of T-1 encoded frames (`history`) and an
        instruction (text_ids, text_mask) of the profile's text length, all on the model's device.
        """
        from tokenbench.sim.spec import SENSORS

        device = self.head.net[0].weight.device
        g = torch.Generator().manual_seed(0)
        rgb = torch.randint(0, 256, (batch, *SENSORS.rgb_shape), generator=g, dtype=torch.uint8)
        bev = (torch.rand((batch, *SENSORS.bev_shape), generator=g) < 0.2).to(torch.uint8) * 255
        speed = torch.full((batch,), 8.0)
        n_hist = max(self.frames - 1, 0) * self.tokens_per_frame
        d, dk = self.encoder.config.dim, self.encoder.key_dim
        history = FrameTokens(
            tokens=torch.randn(batch, n_hist, d, generator=g),
            attn_received=torch.full((batch, n_hist), 0.01),
            keys=torch.randn(batch, n_hist, dk, generator=g),
        ).to(device)
        # trimmed as the streaming driver trims it: cost is measured on the step the agent runs
        text_ids, text_mask = trim_padding(*self.encode_text(["follow the road and keep your lane"] * batch))
        return dict(
            rgb=rgb.to(device),
            bev=bev.to(device),
            speed=speed.to(device),
            history=history,
            text_ids=text_ids,
            text_mask=text_mask,
        )
