"""DGCNN (Wang et al., ACM TOG 2019): EdgeConv on a dynamic k-nearest-neighbour graph.

EdgeConv 1 on the k = 20 nearest points in space, EdgeConv 2 on the k nearest in the first
layer's feature space (the dynamic graph), each edge feature ``[x_i, x_j − x_i]`` through one shared
layer and max-pooled over the neighbours; both layers' outputs concatenated and mixed by a linear
layer. Self-supervised objective: each group rebuilt (Chamfer L2) from its centre point's
feature, a local autoencoder of the neighbourhoods the graph sees.

Deviations for a 2-core CPU budget: two EdgeConv layers instead of four, width 64, neighbours
searched inside each patch (quadratic in the patch size S only); the objective is ours (DGCNN
was trained with labels).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from gaussianfusion_core.encoders.base import (
    Between,
    EncoderParams,
    GroupDecoder,
    PatchBatch,
    PatchEncoder,
    gather_points,
    group_reconstruction,
    knn_positions,
    mlp,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class DGCNNParams(EncoderParams):
    """``k``: neighbours of the EdgeConv graph."""

    k: int = 20

    constraints: ClassVar[dict] = {"k": Between(int, 2, 128)}


class EdgeConv(nn.Module):
    """(B, S, C) features, (B, S, k) neighbour positions → (B, S, out): one shared layer on
    ``[x_i, x_j − x_i]`` as in DGCNN, computed as ``(Θ − Φ) x_i + Φ x_j`` so that the layer runs
    once per point and only a sum runs per edge; GELU, max over the neighbours."""

    def __init__(self, channels: int, out: int):
        super().__init__()
        self.centre = nn.Linear(channels, out)
        self.neighbour = nn.Linear(channels, out, bias=False)

    def forward(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        around = gather_points(self.neighbour(features), neighbours)               # (B, S, k, out)
        centre = self.centre(features) - self.neighbour(features)
        return F.gelu(centre[:, :, None] + around).max(dim=2).values


class DGCNN(PatchEncoder):
    def __init__(self, params: DGCNNParams, channels: int):
        super().__init__()
        width = params.width
        self.k = params.k
        self.edge1 = EdgeConv(channels, width)
        self.edge2 = EdgeConv(width, width)
        self.mix = mlp(2 * width, width)
        self.decoder = GroupDecoder(width, params.group_points, channels - 3)
        self.dims = width

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        first = self.edge1(batch.points, knn_positions(batch.xyz, self.k))
        second = self.edge2(first, knn_positions(first, self.k))
        return self.mix(torch.cat([first, second], dim=-1))

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        return group_reconstruction(self.decoder, gather_points(self(batch), batch.centres), batch)


SPECS = [EncoderSpec("dgcnn", "DGCNN EdgeConv on a dynamic kNN graph (k = 20), group reconstruction",
                     DGCNNParams, DGCNN)]
