"""Training data: recorded expert episodes -> frames, T-frame samples and cached encoder features.

    FrameStore    every recorded frame of a split, concatenated:  rgb [F,128,128,3] uint8, bev [F,3,64,64]
                  uint8, speed [F], waypoints [F,10,2] (the expert's targets)
    SampleSet     one sample per (episode, step): frame_index [S, T] (global frame ids of the window,
                  `window_steps`: T frames frame_stride apart, replicated before step 0), target [S,10,2],
                  text_ids / text_mask [S, L], and per sample the instruction text and its kind (the
                  bank class of the text shown, misleading ones included: `balance.sample_weights`)
    FeatureBank   the frozen encoder's output for every frame: tokens [F,N,D] (float16 in memory),
                  attn_received [F,N], keys [F,N,Dk]; `window(frame_index [B,T])` -> FrameTokens [B,T*N,...]

Episodes are split by id: every `heldout_every`-th episode (sorted ids) is held out for open-loop
evaluation and never trained on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from tokenbench.model.encoder import FrameTokens
from tokenbench.model.stream import window_steps
from tokenbench.model.text import TextTokenizer
from tokenbench.sim.dataset import Episode, load_episodes


def split_episodes(episodes: Sequence[Episode], heldout_every: int) -> tuple[list[Episode], list[Episode]]:
    """(train, heldout): every heldout_every-th episode by sorted id is held out (at least one each)."""
    ordered = sorted(episodes, key=lambda e: str(e.meta["id"]))
    if len(ordered) < 2:
        raise ValueError(f"need at least 2 episodes to hold one out, got {len(ordered)}")
    every = max(2, int(heldout_every))
    held = [e for i, e in enumerate(ordered) if i % every == every - 1] or [ordered[-1]]
    held_ids = {id(e) for e in held}
    return [e for e in ordered if id(e) not in held_ids], held


@dataclass
class FrameStore:
    rgb: Tensor
    bev: Tensor
    speed: Tensor
    waypoints: Tensor
    offsets: list[int]  # first global frame id of each episode
    episodes: list[Episode]

    @staticmethod
    def from_episodes(episodes: Sequence[Episode]) -> FrameStore:
        offsets, total = [], 0
        for ep in episodes:
            offsets.append(total)
            total += ep.steps

        def cat(name: str) -> Tensor:
            joined = torch.from_numpy(np.concatenate([ep.arrays[name] for ep in episodes], axis=0))
            # Each episode's array becomes a view of the joined one, so the frames are held once and not
            # twice (with two DAgger rounds the images alone are ~4 GB; stage-3 workers each hold them).
            for ep, start in zip(episodes, offsets, strict=True):
                ep.arrays[name] = joined[start : start + ep.steps].numpy()
            return joined

        return FrameStore(
            rgb=cat("rgb"),
            bev=cat("bev"),
            speed=cat("speed"),
            waypoints=cat("waypoints"),
            offsets=offsets,
            episodes=list(episodes),
        )

    def __len__(self) -> int:
        return int(self.speed.shape[0])


def bev_targets(bev: Tensor, grid: tuple[int, int]) -> Tensor:
    """BEV occupancy targets at twice the token grid: uint8 [B,C,64,64] -> float [B, C, 2Hg, 2Wg] in [0,1]."""
    return F.adaptive_avg_pool2d(bev.float() / 255.0, (2 * grid[0], 2 * grid[1]))


@dataclass
class SampleSet:
    frame_index: Tensor  # [S, T] long
    target: Tensor  # [S, 10, 2]
    text_ids: Tensor  # [S, L] long
    text_mask: Tensor  # [S, L] bool
    instructions: list[str]
    # the instruction kind of each sample ("" where an episode records none, e.g. synthetic data)
    kinds: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.kinds:
            self.kinds = [""] * len(self.instructions)
        if len(self.kinds) != len(self.instructions):
            raise ValueError(f"{len(self.kinds)} kinds for {len(self.instructions)} instructions")

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])

    def subset(self, index: Tensor) -> SampleSet:
        idx = index.tolist()
        return SampleSet(
            self.frame_index[index],
            self.target[index],
            self.text_ids[index],
            self.text_mask[index],
            [self.instructions[i] for i in idx],
            [self.kinds[i] for i in idx],
        )

    @staticmethod
    def build(
        store: FrameStore,
        frames: int,
        frame_stride: int,
        sample_stride: int,
        tokenizer: TextTokenizer,
        text_tokens: int,
    ) -> SampleSet:
        index, targets, texts, kinds = [], [], [], []
        for ep, offset in zip(store.episodes, store.offsets):
            info = ep.meta.get("instruction_info") or []
            for step in range(0, ep.steps, max(1, sample_stride)):
                index.append([offset + s for s in window_steps(step, frames, frame_stride)])
                targets.append(store.waypoints[offset + step])
                texts.append(ep.instruction_at(step))
                shown = int(ep.arrays["instruction_index"][step])
                kinds.append(str(info[shown].get("kind", "")) if shown < len(info) else "")
        if not index:
            raise ValueError("no samples: the episodes have no steps")
        unique = sorted(set(texts))
        ids, mask = tokenizer.encode(unique, text_tokens)
        row = {t: i for i, t in enumerate(unique)}
        rows = torch.tensor([row[t] for t in texts])
        return SampleSet(
            frame_index=torch.tensor(index, dtype=torch.long),
            target=torch.stack(targets),
            text_ids=ids[rows],
            text_mask=mask[rows],
            instructions=texts,
            kinds=kinds,
        )

    @staticmethod
    def concat(first: SampleSet, second: SampleSet, second_offset: int) -> SampleSet:
        """`first` then `second`, whose frame ids are shifted by `second_offset` (the frame count of the
        bank `second` is appended to, FeatureBank.concat), with the same tokenizer and text length."""
        if first.text_ids.shape[1] != second.text_ids.shape[1]:
            raise ValueError(
                f"cannot concatenate samples with text lengths {first.text_ids.shape[1]} "
                f"and {second.text_ids.shape[1]}"
            )
        return SampleSet(
            frame_index=torch.cat([first.frame_index, second.frame_index + int(second_offset)]),
            target=torch.cat([first.target, second.target]),
            text_ids=torch.cat([first.text_ids, second.text_ids]),
            text_mask=torch.cat([first.text_mask, second.text_mask]),
            instructions=first.instructions + second.instructions,
            kinds=first.kinds + second.kinds,
        )

    def spread(self, count: int) -> SampleSet:
        """At most `count` samples evenly spread over the set (deterministic)."""
        if count >= len(self):
            return self
        return self.subset(torch.linspace(0, len(self) - 1, count).round().long().unique())


@dataclass
class FeatureBank:
    tokens: Tensor  # [F, N, D] float16
    attn_received: Tensor  # [F, N] float32
    keys: Tensor  # [F, N, Dk] float16

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    @staticmethod
    def concat(*banks: FeatureBank) -> FeatureBank:
        """The frames of every bank, in order (a bank's ids shift by the frame count of those before it)."""
        if not banks:
            raise ValueError("FeatureBank.concat needs at least one bank")
        return FeatureBank(
            torch.cat([b.tokens for b in banks]),
            torch.cat([b.attn_received for b in banks]),
            torch.cat([b.keys for b in banks]),
        )

    def window(self, frame_index: Tensor) -> FrameTokens:
        """frame_index [B, T] -> FrameTokens [B, T*N, ...] (frame-major, oldest first), float32."""
        b, t = frame_index.shape
        n = self.tokens.shape[1]
        flat = frame_index.reshape(-1)
        return FrameTokens(
            tokens=self.tokens[flat].float().reshape(b, t * n, -1),
            attn_received=self.attn_received[flat].float().reshape(b, t * n),
            keys=self.keys[flat].float().reshape(b, t * n, -1),
        )


@torch.inference_mode()
def encode_store(
    encoder: torch.nn.Module, store: FrameStore, batch: int = 64, progress: bool = False
) -> FeatureBank:
    """Run the frozen encoder once over every frame of the store."""
    from tqdm import tqdm

    encoder.eval()
    toks, attn, keys = [], [], []
    starts = range(0, len(store), batch)
    for s in tqdm(starts, desc="encode frames", disable=not progress, leave=False):
        out = encoder(store.rgb[s : s + batch], store.bev[s : s + batch], store.speed[s : s + batch])
        toks.append(out.tokens.half())
        attn.append(out.attn_received.float())
        keys.append(out.keys.half())
    return FeatureBank(torch.cat(toks), torch.cat(attn), torch.cat(keys))


def load_split(data_dir: Path, heldout_every: int) -> tuple[FrameStore, FrameStore]:
    """(train, heldout) frame stores of the data directory."""
    train, held = split_episodes(load_episodes(Path(data_dir)), heldout_every)
    return FrameStore.from_episodes(train), FrameStore.from_episodes(held)
