"""The method's hybrid encoder (its Eq. 2.27 / 4.14): Concat[PointNet++, EdgeConv, MAE] → MLP → 128-d.

The three branches are this package's ``pointnet2``, ``dgcnn`` and ``point_mae`` models, each with
its own objective; their per-point features are concatenated and an MLP maps them to
``out_dims`` (128). Training minimises the sum of the three branch objectives and the
reconstruction of each group from the fused 128-d feature of its centre point, so the MLP is trained
too. ``hybrid_geometric`` (our extension) is the same model with today's geometric descriptors
beside its output, each group of columns standardised to unit weight and the learned group scaled
by ``learned_weight``.

Deviations: those of the three branches (see their modules); the method trained the fusion
jointly as well, with no further detail given, so the fusion objective is ours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from gaussianfusion_core.constraints import Between
from gaussianfusion_core.encoders.base import (
    GroupDecoder,
    PatchBatch,
    PatchEncoder,
    gather_points,
    group_reconstruction,
    mlp,
)
from gaussianfusion_core.encoders.dgcnn import DGCNN, DGCNNParams
from gaussianfusion_core.encoders.point_mae import PointMAE, PointMAEParams
from gaussianfusion_core.encoders.pointnet2 import PointNet2, PointNet2Params
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class HybridParams(PointMAEParams, DGCNNParams, PointNet2Params):
    """Every branch's parameters, and ``out_dims`` of the fused embedding."""

    out_dims: int = 128

    constraints: ClassVar[dict] = {"out_dims": Between(int, 2, 4096)}


@dataclass(frozen=True)
class HybridGeometricParams(HybridParams):
    """``learned_weight``: scale of the learned columns beside the geometric descriptors (1 = the
    learned group weighs as much as one descriptor group; 0 = the descriptors alone)."""

    learned_weight: float = 0.5

    constraints: ClassVar[dict] = {"learned_weight": Between(float, 0.0, 10.0)}


class Hybrid(PatchEncoder):
    def __init__(self, params: HybridParams, channels: int):
        super().__init__()
        self.branches = torch.nn.ModuleList([PointNet2(params, channels), DGCNN(params, channels),
                                             PointMAE(params, channels)])
        self.fuse = mlp(sum(branch.dims for branch in self.branches), params.out_dims, params.out_dims,
                        last_activation=False)
        self.decoder = GroupDecoder(params.out_dims, params.group_points, channels - 3)
        self.dims = params.out_dims

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        return self.fuse(torch.cat([branch(batch) for branch in self.branches], dim=-1))

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        pointnet2, dgcnn, mae = self.branches
        features = [pointnet2(batch), dgcnn(batch), mae(batch)]
        losses = [group_reconstruction(branch.decoder, gather_points(values, batch.centres), batch)
                  for branch, values in zip((pointnet2, dgcnn), features[:2])]
        losses.append(mae.loss(batch, generator))
        fused = self.fuse(torch.cat(features, dim=-1))
        return sum(losses) + group_reconstruction(self.decoder, gather_points(fused, batch.centres), batch)


SPECS = [
    EncoderSpec("hybrid", "the method's Concat[PointNet++, EdgeConv, MAE] → MLP → 128-d", HybridParams, Hybrid),
    EncoderSpec("hybrid_geometric", "hybrid beside the geometric descriptors (our extension)", HybridGeometricParams,
                Hybrid, with_geometric=True),
]
