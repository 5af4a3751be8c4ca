"""PointNet (Qi et al., CVPR 2017) as a patch autoencoder.

A shared per-point MLP (3 + C → w → 2w), max-pooled into one code per patch; the code is decoded
into ``reconstructed_points`` points and trained by Chamfer L2 against the patch, as the PointNet
autoencoders of Achlioptas et al. (ICML 2018) are. Each point's embedding is its own feature beside
its patch's code (PointNet's segmentation head), averaged over the patches holding it.

Deviations for a 2-core CPU budget: width 64 (PointNet: 64 → 1024), no input/feature transform
nets (the patches are already centred and scaled), 128 reconstructed points per patch; each group
is also rebuilt from its centre's embedding, so that the per-point features get a gradient of
their own rather than through the max-pool alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from gaussianfusion_core.constraints import Between
from gaussianfusion_core.encoders.base import (
    EncoderParams,
    GroupDecoder,
    PatchBatch,
    PatchEncoder,
    chamfer,
    gather_points,
    group_reconstruction,
    mlp,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class PointNetParams(EncoderParams):
    """``reconstructed_points``: points the patch code is decoded into."""

    reconstructed_points: int = 128

    constraints: ClassVar[dict] = {"reconstructed_points": Between(int, 8, 4096)}


class PointNetAutoencoder(PatchEncoder):
    def __init__(self, params: PointNetParams, channels: int):
        super().__init__()
        width = params.width
        self.points = mlp(channels, width, 2 * width)
        self.patch_decoder = GroupDecoder(2 * width, params.reconstructed_points)
        self.group_decoder = GroupDecoder(4 * width, params.group_points, channels - 3)
        self.dims = 4 * width

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        local = self.points(batch.points)
        code = local.amax(dim=1, keepdim=True)
        return torch.cat([local, code.expand_as(local)], dim=-1)

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        features = self(batch)
        code = features[:, 0, features.shape[-1] // 2:]
        patch = chamfer(self.patch_decoder(code)[0], batch.xyz)
        return patch + group_reconstruction(self.group_decoder, gather_points(features, batch.centres), batch)


SPECS = [EncoderSpec("pointnet", "PointNet shared MLP + max-pool patch autoencoder (Chamfer)",
                     PointNetParams, PointNetAutoencoder)]
