"""PointNet++ (Qi et al., NeurIPS 2017): single-scale set abstraction and feature propagation.

SA 1: each of the patch's G groups (K nearest points) through a mini-PointNet; SA 2: the first G/4
group centres (an FPS prefix, so itself an FPS) each over its ``coarse_neighbours`` nearest SA 1
centres, their offsets beside their features; FP 2 and FP 1: inverse-distance 3-NN interpolation
back to the G centres and then to every point, each concatenated with that level's skip features
and a shared MLP. Self-supervised objective: each group is rebuilt (Chamfer L2) from the
propagated feature of its centre point, so the whole down-and-up path is trained.

Deviations for a 2-core CPU budget: two levels instead of four, SSG only (no MSG), widths
w = 64 at SA 1, FP 2 and FP 1 and 2w at SA 2 (PointNet++: 64 → 1,024); the
objective is ours (PointNet++ was trained with labels).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from gaussianfusion_core.constraints import Between
from gaussianfusion_core.encoders.base import (
    EncoderParams,
    GroupDecoder,
    MiniPointNet,
    PatchBatch,
    PatchEncoder,
    gather_points,
    group_reconstruction,
    knn_positions,
    mlp,
    propagate,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class PointNet2Params(EncoderParams):
    """``coarse_neighbours``: SA 1 centres pooled by each SA 2 centre."""

    coarse_neighbours: int = 8

    constraints: ClassVar[dict] = {"coarse_neighbours": Between(int, 2, 256)}


class PointNet2(PatchEncoder):
    def __init__(self, params: PointNet2Params, channels: int):
        super().__init__()
        width = params.width
        self.coarse_neighbours = params.coarse_neighbours
        self.sa1 = MiniPointNet(channels, width)
        self.sa2 = MiniPointNet(3 + width, 2 * width)
        self.fp2 = mlp(3 * width, width)
        self.fp1 = mlp(width + channels, width, width)
        self.decoder = GroupDecoder(width, params.group_points, channels - 3)
        self.dims = width

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        centres = batch.centre_xyz()                                       # (B, G, 3)
        level1 = self.sa1(batch.grouped())                                 # (B, G, w)
        coarse = max(1, centres.shape[1] // 4)
        nearest = knn_positions(centres, self.coarse_neighbours)[:, :coarse]  # (B, G/4, k)
        offsets = gather_points(centres, nearest) - centres[:, :coarse, None]
        level2 = self.sa2(torch.cat([offsets * 4.0, gather_points(level1, nearest)], dim=-1))
        up = self.fp2(torch.cat([propagate(centres[:, :coarse], level2, centres), level1], dim=-1))
        return self.fp1(torch.cat([propagate(centres, up, batch.xyz), batch.points], dim=-1))

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        return group_reconstruction(self.decoder, gather_points(self(batch), batch.centres), batch)


SPECS = [EncoderSpec("pointnet2", "PointNet++ set abstraction (SSG) + feature propagation, group reconstruction",
                     PointNet2Params, PointNet2)]
