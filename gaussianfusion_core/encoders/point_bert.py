"""Point-BERT (Yu et al., CVPR 2022): a discrete tokenizer of groups, then masked token prediction.

Stage 1 (the first ``tokenizer_share`` of the steps): a dVAE — each group through a mini-PointNet
to logits over a ``vocabulary`` of codes, a Gumbel-softmax sample (temperature annealed from 1 to
0.1) mixing a learned codebook, decoded back into the group's points; loss Chamfer L2 plus
``kl_weight`` × KL(q ‖ uniform). Stage 2 (the rest, tokenizer frozen): a second mini-PointNet embeds
the groups, a contiguous block of ``mask_low``–``mask_high`` of each patch's groups (the nearest
groups of a random one) is replaced by a mask token, and a transformer predicts the tokenizer's
code of every masked group (cross-entropy). Embedding: each group's token beside that transformer's
output over all groups, interpolated to every point from the group centres.

Deviations for a 2-core CPU budget: vocabulary 64 (8,192), width 64 (384), depth 2 (12), an MLP
decoder instead of the DGCNN + FoldingNet one, no MoCo term, no point patch mixing.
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
    MiniPointNet,
    PatchBatch,
    PatchEncoder,
    TransformerEncoder,
    group_reconstruction,
    mlp,
    propagate,
)
from gaussianfusion_core.encoders.registry import EncoderSpec


@dataclass(frozen=True)
class PointBERTParams(EncoderParams):
    """``vocabulary`` codes of the dVAE; ``tokenizer_share`` of the steps spent on it; ``kl_weight``;
    block masking between ``mask_low`` and ``mask_high`` of the groups; transformer ``depth``, ``heads``."""

    vocabulary: int = 64
    tokenizer_share: float = 0.5
    kl_weight: float = 0.1
    mask_low: float = 0.25
    mask_high: float = 0.45
    depth: int = 2
    heads: int = 4

    constraints: ClassVar[dict] = {
        "vocabulary": Between(int, 2, 65_536), "tokenizer_share": Between(float, 0.05, 0.95),
        "kl_weight": Between(float, 0.0, 10.0), "mask_low": Between(float, 0.01, 0.95),
        "mask_high": Between(float, 0.01, 0.95), "depth": Between(int, 1, 24), "heads": Between(int, 1, 32)}


class PointBERT(PatchEncoder):
    def __init__(self, params: PointBERTParams, channels: int):
        super().__init__()
        width = params.width
        self.params = params
        self.tokenizer = MiniPointNet(channels, width)
        self.to_logits = nn.Linear(width, params.vocabulary)
        self.codebook = nn.Embedding(params.vocabulary, width)
        self.reconstruct = GroupDecoder(width, params.group_points, channels - 3)
        self.tokens = MiniPointNet(channels, width)
        self.position = mlp(3, width, width, last_activation=False)
        self.mask_token = nn.Parameter(torch.zeros(width))
        self.transformer = TransformerEncoder(width, params.depth, params.heads)
        self.predict = nn.Linear(width, params.vocabulary)
        self.dims = 2 * width
        self.progress = 0.0

    def begin_step(self, step: int, steps: int) -> None:
        self.progress = step / max(1, steps)

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        tokens = self.tokens(batch.grouped())
        encoded = torch.cat([tokens, self.transformer(tokens + self.position(batch.centre_xyz()))], dim=-1)
        return propagate(batch.centre_xyz(), encoded, batch.xyz)

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        grouped = batch.grouped()
        if self.progress < self.params.tokenizer_share:
            logits = self.to_logits(self.tokenizer(grouped))
            temperature = 1.0 - 0.9 * self.progress / self.params.tokenizer_share
            uniform = torch.rand(logits.shape, generator=generator).to(logits.device).clamp(1e-9, 1 - 1e-9)
            soft = F.softmax((logits - torch.log(-torch.log(uniform))) / temperature, dim=-1)
            rebuilt = group_reconstruction(self.reconstruct, soft @ self.codebook.weight, batch)
            log_q = F.log_softmax(logits, dim=-1)
            kl = (log_q.exp() * (log_q + torch.log(torch.tensor(float(logits.shape[-1]))))).sum(-1).mean()
            return rebuilt + self.params.kl_weight * kl
        with torch.no_grad():
            codes = self.to_logits(self.tokenizer(grouped)).argmax(dim=-1)
        centres = batch.centre_xyz()
        masked = self._block_mask(centres, generator)
        tokens = torch.where(masked[..., None], self.mask_token, self.tokens(grouped))
        logits = self.predict(self.transformer(tokens + self.position(centres)))
        return F.cross_entropy(logits[masked], codes[masked])

    def _block_mask(self, centres: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(B, G) bool: for each patch, the nearest groups of a random group, a random share
        between ``mask_low`` and ``mask_high`` of them."""
        batch, count = centres.shape[:2]
        low, high = sorted((self.params.mask_low, self.params.mask_high))
        share = low + (high - low) * torch.rand(batch, generator=generator)
        seeds = torch.randint(count, (batch,), generator=generator)
        distance = torch.cdist(centres[torch.arange(batch), seeds][:, None], centres)[:, 0]  # (B, G)
        rank = distance.argsort(dim=1).argsort(dim=1)
        hidden = (share * count).round().clamp(1, count - 1).to(rank.device)
        return rank < hidden[:, None]


SPECS = [EncoderSpec("point_bert", "Point-BERT dVAE tokenizer + masked token prediction (block mask 0.25–0.45)",
                     PointBERTParams, PointBERT)]
