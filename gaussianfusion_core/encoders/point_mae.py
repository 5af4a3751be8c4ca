"""Point-MAE (Pang et al., ECCV 2022): masked autoencoding of point groups.

Each group becomes a token through a mini-PointNet; its centre, through an MLP, the position
embedding. A random ``mask_ratio`` of each patch's tokens is hidden; a transformer encoder sees the
visible ones, a lighter decoder sees them with a shared mask token in place of each hidden one,
and a linear head rebuilds every hidden group's points, scored by Chamfer L2 on the masked groups
only. Embedding: the encoder over all tokens, interpolated to every point by inverse-distance 3-NN
from the group centres (as Point-MAE's segmentation head does), beside each group's token.

Deviations for a 2-core CPU budget: width 64 (384), encoder depth 2 (12), decoder depth 1 (4),
4 heads (6), G = 32 groups of K = 32 per patch of 512 points (64 × 32 per 2,048-point object).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from gaussianfusion_core.constraints import Between
from gaussianfusion_core.encoders.base import (
    EncoderParams,
    GroupDecoder,
    MiniPointNet,
    PatchBatch,
    PatchEncoder,
    TransformerEncoder,
    gather_points,
    group_reconstruction,
    mlp,
    propagate,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class PointMAEParams(EncoderParams):
    """``mask_ratio`` of each patch's groups hidden; transformer ``depth``, ``decoder_depth``,
    ``heads`` (width must divide by heads)."""

    mask_ratio: float = 0.6
    depth: int = 2
    decoder_depth: int = 1
    heads: int = 4

    constraints: ClassVar[dict] = {"mask_ratio": Between(float, 0.05, 0.95), "depth": Between(int, 1, 24),
                                   "decoder_depth": Between(int, 1, 24), "heads": Between(int, 1, 32)}


class PointMAE(PatchEncoder):
    def __init__(self, params: PointMAEParams, channels: int):
        super().__init__()
        width = params.width
        self.mask_ratio = params.mask_ratio
        self.tokens = MiniPointNet(channels, width)
        self.position = mlp(3, width, width, last_activation=False)
        self.encoder = TransformerEncoder(width, params.depth, params.heads)
        self.decoder = TransformerEncoder(width, params.decoder_depth, params.heads)
        self.mask_token = nn.Parameter(torch.zeros(width))
        self.head = GroupDecoder(width, params.group_points, channels - 3)
        self.dims = 2 * width

    def encode(self, batch: PatchBatch) -> torch.Tensor:
        """(B, G, 2 width): each group's token beside the encoder's output with every group visible
        (Point-MAE's segmentation head also reads more than the last layer)."""
        tokens = self.tokens(batch.grouped())
        return torch.cat([tokens, self.encoder(tokens + self.position(batch.centre_xyz()))], dim=-1)

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        return propagate(batch.centre_xyz(), self.encode(batch), batch.xyz)

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        tokens, position = self.tokens(batch.grouped()), self.position(batch.centre_xyz())
        count = tokens.shape[1]
        hidden = max(1, min(count - 1, int(round(self.mask_ratio * count))))
        order = torch.rand(tokens.shape[:2], generator=generator).argsort(dim=1).to(tokens.device)
        visible, masked = order[:, hidden:], order[:, :hidden]
        encoded = self.encoder(gather_points(tokens + position, visible))
        full = self.mask_token.expand(*tokens.shape[:2], -1).clone()
        full = full.scatter(1, visible[..., None].expand_as(encoded), encoded)
        decoded = self.decoder(full + position)
        where = torch.zeros(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        where.scatter_(1, masked, True)
        return group_reconstruction(self.head, decoded, batch, where)


SPECS = [EncoderSpec("point_mae", "Point-MAE masked group autoencoder (mask 0.6, Chamfer L2 on masked groups)",
                     PointMAEParams, PointMAE)]
