"""Stage 1: perception pretraining of the vision encoder, then it is frozen for every later stage.

SToRM uses LMDrive's pretrained encoder (§III-A); LMDrive pretrains it on perception tasks (detection,
traffic light, waypoints) before the LLM stage. Our stand-in targets, from recorded expert episodes:

* BEV occupancy: each token predicts its 2x2 sub-cells of the BEV raster pooled to 2*Hg x 2*Wg
  (vehicles, drivable area, markings): tokens [B, N, D] -> Linear -> [B, C, 2Hg, 2Wg], BCE on soft targets;
* waypoints: the expert's 10 waypoints from the mean token (+ a 2-layer MLP), l1. No instruction is
  shown to the encoder, so this target is ambiguous at forks; it still teaches speed and lane geometry.

    L = l1(waypoints) + w_bev * BCE(occupancy)          (pretraining heads are discarded afterwards)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tokenbench.model.encoder import DrivingEncoder
from tokenbench.sim.spec import SENSORS, WAYPOINTS

from .data import FrameStore, bev_targets
from .loop import FitReport, fit
from .recipe import Recipe

BEV_CHANNEL_NAMES = ("vehicles", "drivable", "markings")  # SensorSpec's BEV channels, in its order


class PretrainHeads(nn.Module):
    def __init__(self, dim: int, grid: tuple[int, int], channels: int = SENSORS.bev_shape[0]) -> None:
        super().__init__()
        self.grid, self.channels = grid, channels
        self.bev = nn.Linear(dim, channels * 4)
        self.waypoints = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2 * WAYPOINTS))

    def bev_logits(self, tokens: Tensor) -> Tensor:
        """tokens [B, N, D] -> [B, C, 2Hg, 2Wg] (each token owns its 2x2 block of sub-cells)."""
        b = tokens.shape[0]
        hg, wg = self.grid
        x = self.bev(tokens).view(b, hg, wg, self.channels, 2, 2)
        return x.permute(0, 3, 1, 4, 2, 5).reshape(b, self.channels, 2 * hg, 2 * wg)

    def waypoint_pred(self, tokens: Tensor) -> Tensor:
        return (self.waypoints(tokens.mean(dim=1)) * 10.0).view(-1, WAYPOINTS, 2)


def pretrain_loss(
    encoder: DrivingEncoder, heads: PretrainHeads, store: FrameStore, idx: Tensor, bev_weight: float
) -> Tensor:
    out = encoder(store.rgb[idx], store.bev[idx], store.speed[idx])
    wp = F.l1_loss(heads.waypoint_pred(out.tokens), store.waypoints[idx])
    occ = F.binary_cross_entropy_with_logits(
        heads.bev_logits(out.tokens), bev_targets(store.bev[idx], heads.grid)
    )
    return wp + bev_weight * occ


def train_encoder(
    encoder: DrivingEncoder, store: FrameStore, recipe: Recipe, progress: bool = True
) -> tuple[FitReport, PretrainHeads]:
    """Train `encoder` in place on the frames of `store`; leaves it frozen. Returns (report, heads)."""
    torch.manual_seed(recipe.seed)
    heads = PretrainHeads(encoder.config.dim, tuple(encoder.config.grid))
    encoder.train()
    for p in encoder.parameters():
        p.requires_grad_(True)
    report = fit(
        list(encoder.parameters()) + list(heads.parameters()),
        lambda idx, step: pretrain_loss(encoder, heads, store, idx, recipe.encoder_bev_weight),
        len(store),
        recipe.encoder,
        recipe.seed,
        "stage 1: encoder",
        progress,
    )
    encoder.eval()
    for p in encoder.parameters():
        p.requires_grad_(False)
    return report, heads


@torch.no_grad()
def pretrain_errors(
    encoder: DrivingEncoder, heads: PretrainHeads, store: FrameStore, batch: int = 64, limit: int = 2000
) -> dict:
    """Held-out errors of the pretraining targets: waypoint l1 (m), BEV occupancy BCE / l1, and the BCE of
    each BEV channel (named as `SensorSpec` orders them)."""
    encoder.eval()
    idx_all = torch.linspace(0, len(store) - 1, min(len(store), limit)).round().long().unique()
    wp, bce, l1, per_channel = [], [], [], []
    for s in range(0, len(idx_all), batch):
        idx = idx_all[s : s + batch]
        out = encoder(store.rgb[idx], store.bev[idx], store.speed[idx])
        target = bev_targets(store.bev[idx], heads.grid)
        logits = heads.bev_logits(out.tokens)
        wp.append(
            F.l1_loss(heads.waypoint_pred(out.tokens), store.waypoints[idx], reduction="sum")
            / (2 * WAYPOINTS)
        )
        elementwise = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        bce.append(elementwise.sum() / target[0].numel())
        per_channel.append(elementwise.sum(dim=(0, 2, 3)) / target[0, 0].numel())
        l1.append(F.l1_loss(torch.sigmoid(logits), target, reduction="sum") / target[0].numel())
    n = len(idx_all)
    return {
        "frames": n,
        "waypoint_l1_m": float(sum(wp) / n),
        "bev_bce": float(sum(bce) / n),
        "bev_l1": float(sum(l1) / n),
        "bev_bce_per_channel": dict(zip(BEV_CHANNEL_NAMES, (sum(per_channel) / n).tolist(), strict=True)),
    }
