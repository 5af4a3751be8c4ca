"""The splat optimisation's settings (``OptimiseParams``: its schedule, learning rates,
densification and pruning; ``[splats_optimised]`` in a flight's manifest), apart from the
optimisation itself (``splat.optimise``) so that reading a manifest does not import torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from gaussianfusion_core.constraints import Between, Constrained


@dataclass(frozen=True)
class OptimiseParams(Constrained):
    """The schedule and learning rates (see ``splat.optimise``); lengths in CRS units;
    ``max_width``: px of the frames as optimised and scored (read by ``frames.posed_frames``)."""

    steps: int = 300
    seconds: float = 0.0
    seed: int = 0
    holdout_every: int = 8
    max_width: int = 256
    sh_degree: int = 0
    ssim_weight: float = 0.2
    position_lr: float = 1.6e-4
    scale_lr: float = 1e-2
    rotation_lr: float = 1e-3
    opacity_lr: float = 5e-2
    colour_lr: float = 1e-2
    opacity_floor: float = 0.1
    densify_every: int = 50
    densify_from: int = 50
    densify_until: float = 0.6
    grad_threshold: float = 2e-4
    dense_fraction: float = 0.01
    prune_opacity: float = 0.005
    prune_scale: float = 0.1
    max_splats: int = 300_000

    constraints: ClassVar[dict] = {
        "steps": Between(int, 0, 1_000_000), "seconds": Between(float, 0.0, None), "seed": Between(int, 0, None),
        "holdout_every": Between(int, 2, 1000), "max_width": Between(int, 16, 8192), "sh_degree": Between(int, 0, 1),
        "ssim_weight": Between(float, 0.0, 1.0), "position_lr": Between(float, 0.0, 1.0),
        "scale_lr": Between(float, 0.0, 1.0), "rotation_lr": Between(float, 0.0, 1.0),
        "opacity_lr": Between(float, 0.0, 1.0), "colour_lr": Between(float, 0.0, 1.0),
        "opacity_floor": Between(float, 0.0, 0.99), "densify_every": Between(int, 1, None), "densify_from": Between(int, 0, None),
        "densify_until": Between(float, 0.0, 1.0), "grad_threshold": Between(float, 0.0, None),
        "dense_fraction": Between(float, 0.0, 1.0), "prune_opacity": Between(float, 0.0, 1.0),
        "prune_scale": Between(float, 0.0, None),
        "max_splats": Between(int, 1, None)}
