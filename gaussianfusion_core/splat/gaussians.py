"""The splat model and the algebra shared by initialisation, files and the rasteriser.

A splat is a 3D Gaussian: centre μ, covariance Σ = R S Sᵀ Rᵀ with R the rotation of a unit
quaternion (w, x, y, z) and S = diag(exp(log-scales)), an opacity (stored as its logit, as 3DGS
does) and a colour as spherical harmonics (the DC term and, for degree ≥ 1, the rest; RGB =
0.5 + C₀ · DC). The quaternion and covariance functions work on NumPy arrays and on torch tensors
alike (the rasteriser differentiates through them).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from gaussianfusion_core.errors import InputError

#: How splats are composited (``rasterise``): 3DGS's front-to-back alpha, or the method's normalised weights.
RENDER_MODES = ("alpha", "normalised")
SH_C0 = 0.28209479177387814  # the degree-0 real spherical harmonic, 1 / (2√π)
#: Coefficients per channel beyond the DC term for each SH degree.
SH_REST = {0: 0, 1: 3, 2: 8, 3: 15}


@dataclass(frozen=True, eq=False)
class Splats:
    """N Gaussians. ``centres`` (N, 3) float64 relative to ``origin`` (3,) float64, CRS units;
    ``log_scales`` (N, 3) natural log of the standard deviations along the principal axes (CRS
    units); ``quaternions`` (N, 4) unit (w, x, y, z); ``opacity_logits`` (N,); ``sh_dc`` (N, 3) and
    ``sh_rest`` (N, M, 3) with M ∈ {0, 3, 8, 15} coefficients per channel (coefficient-major);
    ``extras``: name → (N,) per-splat values kept beside the rendering ones (``temperature`` °C,
    ``cluster`` label, ``colour_known`` 0/1); ``crs`` WKT or None; ``antialiased``: trained with
    antialiasing (each splat's opacity is then scaled by √(det Σ₂D / det(Σ₂D + s² I)) when rendered,
    as Mip-Splatting and gsplat's antialiased mode do; SPZ keeps this flag)."""

    centres: np.ndarray
    log_scales: np.ndarray
    quaternions: np.ndarray
    opacity_logits: np.ndarray
    sh_dc: np.ndarray
    sh_rest: np.ndarray | None = None
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    crs: str | None = None
    antialiased: bool = False

    def __post_init__(self) -> None:
        n = len(self.centres)
        arrays = {"centres": (np.float64, (n, 3)), "log_scales": (np.float32, (n, 3)),
                  "quaternions": (np.float32, (n, 4)), "opacity_logits": (np.float32, (n,)),
                  "sh_dc": (np.float32, (n, 3))}
        for name, (dtype, shape) in arrays.items():
            values = np.asarray(getattr(self, name), dtype=dtype)
            if values.shape != shape:
                raise InputError(None, f"splat {name} must have shape {shape}, got {values.shape}")
            if not np.isfinite(values).all():
                raise InputError(None, f"splat {name} holds {int((~np.isfinite(values)).sum())} non-finite values")
            object.__setattr__(self, name, values)
        rest = np.zeros((n, 0, 3), np.float32) if self.sh_rest is None else np.asarray(self.sh_rest, np.float32)
        if rest.ndim != 3 or rest.shape[0] != n or rest.shape[2] != 3 or rest.shape[1] not in SH_REST.values():
            raise InputError(None, f"splat sh_rest must have shape (N, 0|3|8|15, 3), got {rest.shape}")
        object.__setattr__(self, "sh_rest", rest)
        norms = np.linalg.norm(self.quaternions, axis=1)
        if n and norms.min() == 0:
            raise InputError(None, f"{int((norms == 0).sum())} splat quaternions are zero")
        object.__setattr__(self, "quaternions", (self.quaternions / np.where(norms > 0, norms, 1)[:, None]).astype(np.float32))
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        extras = {name: np.asarray(values) for name, values in self.extras.items()}
        for name, values in extras.items():
            if values.shape != (n,):
                raise InputError(None, f"splat extra {name!r} has shape {values.shape}, expected ({n},)")
        object.__setattr__(self, "extras", extras)

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def sh_degree(self) -> int:
        return {m: degree for degree, m in SH_REST.items()}[self.sh_rest.shape[1]]

    def scales(self) -> np.ndarray:
        """(N, 3) standard deviations, CRS units."""
        return np.exp(self.log_scales)

    def opacities(self) -> np.ndarray:
        """(N,) opacity 0–1."""
        return sigmoid(self.opacity_logits)

    def colours(self) -> np.ndarray:
        """(N, 3) the view-independent RGB 0–1 (DC term only, clipped)."""
        return np.clip(sh_to_rgb(self.sh_dc), 0.0, 1.0)

    def covariances(self) -> np.ndarray:
        """(N, 3, 3) float64 covariances, CRS units²."""
        return covariance(self.quaternions.astype(np.float64), self.scales().astype(np.float64))

    def select(self, keep: np.ndarray) -> "Splats":
        """The splats where ``keep`` (N,) bool or an index array selects."""
        return replace(self, centres=self.centres[keep], log_scales=self.log_scales[keep],
                       quaternions=self.quaternions[keep], opacity_logits=self.opacity_logits[keep],
                       sh_dc=self.sh_dc[keep], sh_rest=self.sh_rest[keep],
                       extras={name: values[keep] for name, values in self.extras.items()})

    def with_colours(self, rgb: np.ndarray, **extras: np.ndarray) -> "Splats":
        """The same Gaussians with a view-independent colour ``rgb`` (N, 3) 0–1 (SH degree 0) and
        ``extras`` added."""
        return replace(self, sh_dc=rgb_to_sh(rgb), sh_rest=None, extras={**self.extras, **extras})


def sigmoid(values):
    return 1.0 / (1.0 + np.exp(-values))


def logit(probabilities):
    return np.log(probabilities) - np.log1p(-probabilities)


def rgb_to_sh(rgb):
    """RGB 0–1 → the SH DC coefficient that renders it."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh_dc):
    return 0.5 + SH_C0 * sh_dc


def _namespace(values):
    import sys

    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(values, torch.Tensor) else np


def quaternion_to_rotation(quaternions):
    """(…, 4) quaternions (w, x, y, z), normalised here → (…, 3, 3) rotation matrices (NumPy or torch)."""
    xp = _namespace(quaternions)
    norm = (quaternions * quaternions).sum(-1, **({"keepdims": True} if xp is np else {"keepdim": True})) ** 0.5
    unit = quaternions / norm
    w, x, y, z = (unit[..., axis] for axis in range(4))
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return xp.stack(rows, -1).reshape(*quaternions.shape[:-1], 3, 3)


def small_matmul(a, b):
    """(…, n, k) × (…, k, m) → (…, n, m) for small n, k, m (NumPy or torch, broadcasting), as a
    product summed over k in a fixed order. Not ``@``: torch hands batched products to MKL, whose
    kernels for tiny matrices depend on each one's memory alignment, so the same splats projected
    in two processes differed in their last bits (measured on autzen's nadir view)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def covariance(quaternions, scales):
    """(…, 4) quaternions and (…, 3) standard deviations → (…, 3, 3) Σ = R S Sᵀ Rᵀ (NumPy or torch)."""
    xp = _namespace(quaternions)
    m = quaternion_to_rotation(quaternions) * scales[..., None, :]
    return small_matmul(m, m.transpose(-1, -2) if xp is not np else np.swapaxes(m, -1, -2))


def rotation_to_quaternion(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) proper rotations → (N, 4) unit quaternions (w, x, y, z), w ≥ 0 (Shepperd's method:
    from the largest of the four squared components, so no division by a small number)."""
    r = np.asarray(rotations, dtype=np.float64)
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    squares = np.stack([1 + trace, 1 + 2 * r[:, 0, 0] - trace, 1 + 2 * r[:, 1, 1] - trace,
                        1 + 2 * r[:, 2, 2] - trace], axis=1)               # 4 q_i², each
    largest = squares.argmax(axis=1)
    q = np.empty((len(r), 4))
    for index in range(4):
        rows = largest == index
        if not rows.any():
            continue
        m = r[rows]
        s = np.sqrt(squares[rows, index])                                  # 2 |q_index|
        w = (m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1])
        off = (m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1])
        if index == 0:
            q[rows] = np.stack([s, w[0] / s, w[1] / s, w[2] / s], axis=1) / 2
        elif index == 1:
            q[rows] = np.stack([w[0] / s, s, off[0] / s, off[1] / s], axis=1) / 2
        elif index == 2:
            q[rows] = np.stack([w[1] / s, off[0] / s, s, off[2] / s], axis=1) / 2
        else:
            q[rows] = np.stack([w[2] / s, off[1] / s, off[2] / s, s], axis=1) / 2
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
