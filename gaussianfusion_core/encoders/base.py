"""What every learned encoder shares: parameters declared once with their constraints, the batch
of patches a model sees, the layers the models are built from, and the Chamfer distance.

A model is a ``PatchEncoder``: ``loss(batch, generator)`` is its self-supervised objective on a
batch of patches, ``forward(batch)`` its per-point features (B, S, dims). Inputs per point are the
patch-normalised xyz (centre subtracted, divided by the patch radius) followed by the cloud's
standardised attributes (``point_inputs``); groups are re-centred on their centre point and scaled
by √(S / K) so that a group spans about as much as a patch does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gaussianfusion_core.constraints import Between, Constrained, OneOf
from gaussianfusion_core.errors import InputError

DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class EncoderParams(Constrained):
    """Training budget and tokenisation shared by every learned encoder. ``steps`` optimiser
    steps of ``batch_patches`` patches; ``seconds``: wall-clock cap (hitting it stops early and is
    recorded, and the run is then no longer byte-reproducible); ``patch_points`` S,
    ``groups`` G and ``group_points`` K of the tokenisation; ``width``: feature width of the
    model; ``device``: cpu, cuda or auto (cuda when present)."""

    steps: int = 120
    seconds: float = 600.0
    batch_patches: int = 8
    learning_rate: float = 2e-3
    patch_points: int = 512
    groups: int = 32
    group_points: int = 32
    width: int = 64
    seed: int = 0
    device: str = "cpu"

    constraints: ClassVar[dict] = {
        "steps": Between(int, 1), "seconds": Between(float, 0.1), "batch_patches": Between(int, 1),
        "learning_rate": Between(float, 1e-6, 1.0), "patch_points": Between(int, 16),
        "groups": Between(int, 4), "group_points": Between(int, 4), "width": Between(int, 8, 1024),
        "seed": Between(int, 0), "device": OneOf(DEVICES),
    }

    def __post_init__(self):
        super().__post_init__()
        if self.group_points > self.patch_points or self.groups > self.patch_points:
            raise InputError(None, f"groups ({self.groups}) and group_points ({self.group_points}) "
                                   f"cannot exceed patch_points ({self.patch_points})")

    def torch_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise InputError(None, "device = 'cuda' but torch finds no CUDA device (use 'auto' or 'cpu')")
        return torch.device(self.device)


class PatchBatch(NamedTuple):
    """``points`` (B, S, 3 + C) patch-normalised xyz + attributes; ``groups`` (B, G, K) and
    ``centres`` (B, G) positions inside the patch (long)."""

    points: torch.Tensor
    groups: torch.Tensor
    centres: torch.Tensor

    @property
    def xyz(self) -> torch.Tensor:
        return self.points[..., :3]

    def centre_xyz(self) -> torch.Tensor:
        """(B, G, 3) the group centres' patch-normalised positions."""
        return gather_points(self.xyz, self.centres)

    def grouped(self) -> torch.Tensor:
        """(B, G, K, 3 + C) each group's points, xyz relative to its centre × √(S / K)."""
        points = gather_points(self.points, self.groups)
        scale = float(np.sqrt(self.points.shape[1] / self.groups.shape[2]))
        offsets = (points[..., :3] - self.centre_xyz()[:, :, None]) * scale
        return torch.cat([offsets, points[..., 3:]], dim=-1)


class PatchEncoder(nn.Module):
    """A self-supervised encoder of patches: ``dims`` per-point features."""

    dims: int

    def loss(self, batch: PatchBatch, generator: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, batch: PatchBatch) -> torch.Tensor:
        raise NotImplementedError


def gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``points`` (B, S, C) at ``index`` (B, …) → (B, …, C) (one ``index_select`` of the flattened
    batch, several times faster on CPU than ``gather`` over an expanded index)."""
    batch, size, channels = points.shape
    offsets = torch.arange(batch, device=index.device).reshape(-1, *([1] * (index.dim() - 1))) * size
    picked = points.reshape(batch * size, channels).index_select(0, (index + offsets).reshape(-1))
    return picked.reshape(*index.shape, channels)


def neighbour_max(features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """(B, S, C) features max-pooled over each point's neighbours (B, S, k) → (B, S, C): a running
    maximum over the k neighbour slots (k row selections of the flattened batch), several times
    faster on CPU than gathering (B, S, k, C) and reducing it, and k times smaller."""
    batch, size, channels = features.shape
    flat = features.reshape(batch * size, channels)
    offsets = torch.arange(batch, device=neighbours.device)[:, None] * size
    slots = (neighbours + offsets[..., None]).reshape(batch * size, -1).t()
    pooled = flat.index_select(0, slots[0])
    for slot in slots[1:]:
        pooled = torch.maximum(pooled, flat.index_select(0, slot))
    return pooled.reshape(batch, size, channels)


def mlp(*sizes: int, last_activation: bool = True) -> nn.Sequential:
    """Linear layers over the last axis with GELU between (and after the last when asked)."""
    layers: list[nn.Module] = []
    for index, (size_in, size_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(size_in, size_out))
        if index < len(sizes) - 2 or last_activation:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class MiniPointNet(nn.Module):
    """Point-MAE's group embedding: shared MLP, max-pool, the pooled feature beside each point's,
    a second shared MLP, max-pool. (…, K, C) → (…, out). The second MLP's first layer on
    ``[local, pooled]`` is written as ``A local + B pooled`` so that ``B`` runs once per group."""

    def __init__(self, channels: int, out: int):
        super().__init__()
        self.first = mlp(channels, out, out)
        self.local = nn.Linear(out, out)
        self.pooled = nn.Linear(out, out, bias=False)
        self.second = mlp(out, out, last_activation=False)

    def forward(self, grouped: torch.Tensor) -> torch.Tensor:
        local = self.first(grouped)
        pooled = self.pooled(local.amax(dim=-2, keepdim=True))
        return self.second(F.gelu(self.local(local) + pooled)).amax(dim=-2)


class GroupDecoder(nn.Module):
    """A feature (…, D) → ``points`` xyz offsets (…, points, 3) and the group's mean attributes
    (…, ``attributes``): a group reconstructed."""

    def __init__(self, dims: int, points: int, attributes: int = 0):
        super().__init__()
        self.points, self.attributes = points, attributes
        self.net = mlp(dims, 2 * dims, 3 * points + attributes, last_activation=False)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(features)
        offsets = out[..., : 3 * self.points].reshape(*features.shape[:-1], self.points, 3)
        return offsets, out[..., 3 * self.points:]


def chamfer(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Chamfer L2 as Point-MAE trains with it: mean squared distance from each predicted point to
    its nearest target point plus the same the other way; (…, M, 3) and (…, K, 3) → scalar."""
    squared = torch.cdist(predicted.reshape(-1, *predicted.shape[-2:]), target.reshape(-1, *target.shape[-2:])) ** 2
    return squared.min(dim=2).values.mean() + squared.min(dim=1).values.mean()


def group_reconstruction(decoder: GroupDecoder, features: torch.Tensor, batch: PatchBatch,
                         where: torch.Tensor | None = None) -> torch.Tensor:
    """Each group rebuilt by ``decoder`` from ``features`` (B, G, D): Chamfer L2 of its points
    against the group's real offsets plus the squared error of its mean attributes (so that what
    the cloud carries besides geometry stays in the features); only the groups where ``where``
    (B, G) bool is set, when given."""
    grouped = batch.grouped()
    target, attributes = grouped[..., :3], grouped[..., 3:].mean(dim=2)
    predicted, predicted_attributes = decoder(features)
    if where is not None:
        target, predicted = target[where], predicted[where]
        attributes, predicted_attributes = attributes[where], predicted_attributes[where]
    loss = chamfer(predicted, target)
    if attributes.shape[-1]:
        loss = loss + ((predicted_attributes - attributes) ** 2).mean()
    return loss


def propagate(centres: torch.Tensor, features: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation from the 3 nearest of ``centres`` (B, G, 3) carrying
    ``features`` (B, G, D) onto ``xyz`` (B, S, 3), as PointNet++'s feature propagation and
    Point-MAE's segmentation head do → (B, S, D)."""
    k = min(3, centres.shape[1])
    distance, nearest = torch.cdist(xyz, centres).topk(k, dim=2, largest=False)
    weights = 1.0 / (distance + 1e-8)
    weights = weights / weights.sum(dim=2, keepdim=True)
    # the (B, S, G) interpolation matrix, three weights per row: one batched product
    matrix = torch.zeros((*xyz.shape[:2], centres.shape[1]), dtype=features.dtype, device=features.device)
    return torch.bmm(matrix.scatter_(2, nearest, weights), features)


def knn_positions(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, S, k) positions of each point's k nearest points (itself included, in no particular
    order) in ``points`` (B, S, C): quadratic in the patch size S only. Ranked by
    |x_j|² − 2 x_i·x_j, which orders each row as the distance does, in one batched product."""
    squared = (points * points).sum(dim=-1)
    ranking = torch.baddbmm(squared[:, None, :], points, points.transpose(1, 2), alpha=-2.0)
    return ranking.topk(min(k, points.shape[1]), dim=2, largest=False, sorted=False).indices


class TransformerEncoder(nn.Module):
    """Pre-norm transformer blocks over tokens (B, T, D)."""

    def __init__(self, dims: int, depth: int, heads: int):
        super().__init__()
        layer = nn.TransformerEncoderLayer(dims, heads, 2 * dims, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dims)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.norm(self.blocks(tokens))
