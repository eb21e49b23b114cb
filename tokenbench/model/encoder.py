"""The frozen vision encoder: two CNNs (top-down RGB, BEV raster) and a fusion transformer.

Modelled on LMDrive's encoder (SToRM §III-A; LMDrive `memfuser`, see docs landscape §B.3): one CNN
encodes the camera image into a memory of image tokens, a second CNN encodes the BEV raster into a
grid of queries, and a fusion transformer (self-attention over the BEV queries, cross-attention to the
image memory, MLP) fuses them. As LMDrive pools its 50x50 BEV grid to 10x10 for the LLM, our BEV
features are pooled to the profile's grid (10x10 = N = 100 tokens per frame).

Shapes, for a batch of B frames (one time step each):

    rgb    uint8 [B, 128, 128, 3]   -> RGB CNN  -> memory  [B, M = (128/16)^2 = 64, D]
    bev    uint8 [B, 3, 64, 64]     -> BEV CNN  -> queries [B, Hg*Wg = N, D]  (adaptive average pool)
    speed  float [B]                -> speed embedding added to every query (LMDrive's velocity embedding)
    fusion: `layers` x [self-attention(queries) -> cross-attention(queries, memory) -> MLP], pre-norm
    out    FrameTokens(tokens [B, N, D], attn_received [B, N], keys [B, N, D/heads])

Deviations from LMDrive, stated: no CLS / global token and no traffic-light or waypoint query tokens
(so N = 100, not 106); one top-down camera instead of four views; a few-layer CNN instead of
ResNet-50 / PointPillars. Because there is no CLS token, the encoder provides the signals that CLS-based
reducers need in their no-CLS form (docs reducers-spec §12, option 1): `attn_received` is the
attention each token receives in the last self-attention layer (mean over heads and query positions)
and `keys` are that layer's head-mean keys (ToMe's metric, `k.mean(heads)`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class FrameTokens:
    """Encoder output for a batch of frames (or, concatenated frame-major, for T frames).

    tokens [B, N, D]; attn_received [B, N]; keys [B, N, Dk]. With T frames concatenated the second
    axis is T*N (frame t is rows t*N ... t*N+N-1).
    """

    tokens: Tensor
    attn_received: Tensor
    keys: Tensor

    def __post_init__(self) -> None:
        b, n, _ = self.tokens.shape
        if tuple(self.attn_received.shape) != (b, n):
            raise ValueError(
                f"attn_received must be [B, N] = {(b, n)}, got {tuple(self.attn_received.shape)}"
            )
        if self.keys.dim() != 3 or tuple(self.keys.shape[:2]) != (b, n):
            raise ValueError(f"keys must be [B, N, Dk] with B, N = {(b, n)}, got {tuple(self.keys.shape)}")

    @staticmethod
    def cat(frames: list[FrameTokens]) -> FrameTokens:
        """Concatenate frames along the token axis (frame-major), oldest first."""
        if not frames:
            raise ValueError("FrameTokens.cat needs at least one frame")
        return FrameTokens(
            tokens=torch.cat([f.tokens for f in frames], dim=1),
            attn_received=torch.cat([f.attn_received for f in frames], dim=1),
            keys=torch.cat([f.keys for f in frames], dim=1),
        )

    def to(self, *args, **kwargs) -> FrameTokens:
        return FrameTokens(
            self.tokens.to(*args, **kwargs),
            self.attn_received.to(*args, **kwargs),
            self.keys.to(*args, **kwargs),
        )


@dataclass(frozen=True)
class EncoderConfig:
    dim: int = 128  # D
    grid: tuple[int, int] = (10, 10)  # (Hg, Wg): N = Hg * Wg tokens per frame
    heads: int = 4
    layers: int = 2  # fusion transformer layers
    rgb_channels: tuple[int, ...] = (16, 32, 64)  # then D; each conv halves the resolution
    bev_channels: tuple[int, ...] = (32, 48)
    mlp_ratio: int = 2
    speed_scale: float = 10.0  # m/s; speeds are divided by it before the embedding


def conv_block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.GELU())


def sincos_2d(h: int, w: int, dim: int) -> Tensor:
    """Fixed 2-D sine-cosine positions [h*w, dim] (row-major), as DETR / memfuser use."""
    if dim % 4:
        raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
    quarter = dim // 4
    freq = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    ys, xs = ys.reshape(-1, 1) * freq, xs.reshape(-1, 1) * freq
    return torch.cat([ys.sin(), ys.cos(), xs.sin(), xs.cos()], dim=1)


class SelfAttention(nn.Module):
    """Multi-head self-attention that also returns what the reducers need.

    Weights are computed explicitly (N = 100 is small), so the last layer yields the attention matrix
    [B, heads, N, N] and the keys [B, heads, N, Dh] without a second pass.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.heads, self.head_dim = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        attn = torch.softmax((q @ k.transpose(-1, -2)) / math.sqrt(self.head_dim), dim=-1)  # [B,h,N,N]
        y = (attn @ v).transpose(1, 2).reshape(b, n, d)
        return self.out(y), attn, k


class FusionLayer(nn.Module):
    """Pre-norm decoder layer: self-attention over BEV queries, cross-attention to image memory, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn = SelfAttention(dim, heads)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        y, attn, keys = self.self_attn(self.norm1(x))
        x = x + y
        x = x + self.cross_attn(self.norm2(x), memory, memory, need_weights=False)[0]
        x = x + self.mlp(self.norm3(x))
        return x, attn, keys


class DrivingEncoder(nn.Module):
    """rgb [B,128,128,3] uint8, bev [B,3,64,64] uint8, speed [B] -> FrameTokens (see module docstring)."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        d = config.dim
        chans = (3, *config.rgb_channels, d)
        self.rgb_cnn = nn.Sequential(*[conv_block(a, b, 2) for a, b in zip(chans[:-1], chans[1:])])
        bchans = (3, *config.bev_channels)
        self.bev_cnn = nn.Sequential(
            conv_block(bchans[0], bchans[1], 1),
            *[conv_block(a, b, 2) for a, b in zip(bchans[1:-1], bchans[2:])],
            conv_block(bchans[-1], d, 2),
        )
        hg, wg = config.grid
        self.register_buffer("bev_pos", sincos_2d(hg, wg, d), persistent=False)
        self.rgb_pos_proj = nn.Linear(d, d)  # learned mixing of fixed positions (sizes vary with input)
        self.speed_embed = nn.Sequential(nn.Linear(1, d), nn.GELU(), nn.Linear(d, d))
        self.layers = nn.ModuleList(
            [FusionLayer(d, config.heads, config.mlp_ratio) for _ in range(config.layers)]
        )
        self.norm = nn.LayerNorm(d)

    @property
    def tokens_per_frame(self) -> int:
        return self.config.grid[0] * self.config.grid[1]

    @property
    def key_dim(self) -> int:
        return self.config.dim // self.config.heads

    def forward(self, rgb: Tensor, bev: Tensor, speed: Tensor) -> FrameTokens:
        rgb, bev, speed = check_sensors(rgb, bev, speed)
        img = self.rgb_cnn(rgb.permute(0, 3, 1, 2).float() / 255.0)  # [B, D, 8, 8]
        memory = img.flatten(2).transpose(1, 2)  # [B, M, D]
        mh, mw = img.shape[-2:]
        memory = memory + self.rgb_pos_proj(sincos_2d(mh, mw, self.config.dim).to(memory))
        grid = F.adaptive_avg_pool2d(self.bev_cnn(bev.float() / 255.0), self.config.grid)  # [B, D, Hg, Wg]
        x = grid.flatten(2).transpose(1, 2) + self.bev_pos
        x = x + self.speed_embed((speed.float() / self.config.speed_scale).unsqueeze(-1)).unsqueeze(1)
        attn = keys = None
        for layer in self.layers:
            x, attn, keys = layer(x, memory)
        assert attn is not None and keys is not None
        return FrameTokens(
            tokens=self.norm(x),
            attn_received=attn.mean(dim=(1, 2)),  # mean over heads and query positions -> [B, N]
            keys=keys.mean(dim=1),  # head-mean keys -> [B, N, Dh]
        )


def check_sensors(rgb: Tensor, bev: Tensor, speed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Validate one batch of sensor arrays; raise ValueError naming the problem."""
    from tokenbench.sim.spec import SENSORS

    if rgb.dim() != 4 or tuple(rgb.shape[1:]) != SENSORS.rgb_shape:
        raise ValueError(f"rgb must be [B, {', '.join(map(str, SENSORS.rgb_shape))}], got {tuple(rgb.shape)}")
    if bev.dim() != 4 or tuple(bev.shape[1:]) != SENSORS.bev_shape:
        raise ValueError(f"bev must be [B, {', '.join(map(str, SENSORS.bev_shape))}], got {tuple(bev.shape)}")
    speed = speed.reshape(-1) if speed.dim() == 0 else speed
    if speed.dim() != 1 or speed.shape[0] != rgb.shape[0] or bev.shape[0] != rgb.shape[0]:
        raise ValueError(
            f"rgb, bev and speed need the same batch size, got {rgb.shape[0]}, {bev.shape[0]}, "
            f"{tuple(speed.shape)}"
        )
    if not torch.isfinite(speed.float()).all():
        raise ValueError("speed contains NaN or inf")
    return rgb, bev, speed
