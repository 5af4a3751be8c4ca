"""DGCNN (Wang et al., ACM TOG 2019): EdgeConv on a dynamic k-nearest-neighbour graph.

EdgeConv 1 on the k = 20 nearest points in space, EdgeConv 2 on the k nearest in the first
layer's feature space (the dynamic graph), each edge feature ``[x_i, x_j − x_i]`` through one shared
layer with LeakyReLU and max-pooled over the neighbours; both layers' outputs concatenated and mixed by a linear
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

from gaussianfusion_core.constraints import Between
from gaussianfusion_core.encoders.base import (
    EncoderParams,
    GroupDecoder,
    PatchBatch,
    PatchEncoder,
    gather_points,
    group_reconstruction,
    knn_positions,
    mlp,
    neighbour_max,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class DGCNNParams(EncoderParams):
    """``k``: neighbours of the EdgeConv graph."""

    k: int = 20

    constraints: ClassVar[dict] = {"k": Between(int, 2, 128)}


class EdgeConv(nn.Module):
    """(B, S, C) features, (B, S, k) neighbour positions → (B, S, out): one shared layer on
    ``[x_i, x_j − x_i]`` with LeakyReLU (0.2), max over the neighbours, as in DGCNN. Written as
    ``(Θ − Φ) x_i + Φ x_j``, and since LeakyReLU is increasing the max over j is taken before it:
    ``LeakyReLU((Θ − Φ) x_i + max_j Φ x_j)`` — the same function, with only a gather and a max per
    edge."""

    def __init__(self, channels: int, out: int):
        super().__init__()
        self.centre = nn.Linear(channels, out)
        self.neighbour = nn.Linear(channels, out, bias=False)

    def forward(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        projected = self.neighbour(features)
        return F.leaky_relu(self.centre(features) - projected + neighbour_max(projected, neighbours), 0.2)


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
