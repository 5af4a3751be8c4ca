"""The rasteriser: splats → an image through a camera, in torch on the CPU, differentiable.

1. **Projection** (EWA splatting, Zwicker et al. 2002, as 3DGS does it): centres into the camera,
   covariances by W Σ Wᵀ, then by the projection's Jacobian J (pinhole, at the centre; constant
   for orthographic) to the image: Σ₂D = J W Σ Wᵀ Jᵀ + s² I, with s² = 0.3 px² for alpha
   compositing (3DGS's low-pass filter) and s = σp = 1.8 px for the normalised mode. Splats
   behind ``near`` or whose 3σ footprint misses the image are culled.
2. **Compositing** (``composite``, compiled loops with a hand-written backward pass): splats
   binned into tiles nearest first, then each pixel walks its tile's list front to back —
   ``alpha`` (3DGS: αᵢ = min(0.99, oᵢ exp(−½ dᵀ Σ₂D⁻¹ d)), pairs with α < 1/255 skipped, stopping
   before T would fall below 1e-4) or ``normalised`` (the method's Eq. 4.11 over the ``max_splats``
   (12) nearest splats holding the pixel). In alpha mode each footprint is first shrunk to the box
   where α can still reach 1/255; pairs outside the 3σ ellipse are dropped in both (the method's
   truncation).

Colours are any number of channels per splat (RGB, or °C for thermal), or spherical harmonics
evaluated for each splat's viewing direction (degrees 0–3, 3DGS's real basis and + 0.5 offset).
Memory is proportional to the (tile, splat) pairs, never to pixels × splats.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import torch

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.splat.camera import Camera
from gaussianfusion_core.splat.composite import MIN_ALPHA, TRUNCATION, composite
from gaussianfusion_core.splat.gaussians import RENDER_MODES, Splats, covariance, small_matmul
from gaussianfusion_core.threads import torch_threads

LOW_PASS = 0.3          # px², 3DGS's dilation of every projected covariance (alpha mode)
SIGMA_P = 1.8           # px, the method's footprint floor (normalised mode)
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


class Gaussians(NamedTuple):
    """Splats as torch tensors (float64 or float32, any of them may require grad): ``means`` (N, 3)
    relative to the splats' origin, ``log_scales`` (N, 3), ``quaternions`` (N, 4) w, x, y, z,
    ``opacity_logits`` (N,), ``colours`` (N, C) or spherical harmonics (N, M, C) with M ∈ {1, 4, 9, 16};
    ``antialiased``: scale opacities by the footprint's dilation compensation (see ``Splats``)."""

    means: torch.Tensor
    log_scales: torch.Tensor
    quaternions: torch.Tensor
    opacity_logits: torch.Tensor
    colours: torch.Tensor
    antialiased: bool = False


class Projected(NamedTuple):
    """Per splat: ``means2d`` (N, 2) px, ``conics`` (N, 3) the upper triangle (a, b, c) of Σ₂D⁻¹,
    ``depths`` (N,), ``radii`` (N, 2) the 3σ half-widths in px (0 where culled), ``covariances2d`` (N, 2, 2),
    ``compensations`` (N,) √(det before the dilation / det after)."""

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    covariances2d: torch.Tensor
    compensations: torch.Tensor


@dataclass(frozen=True)
class Render:
    """``image`` (H, W, C); ``coverage`` (H, W) 1 − the transmittance left (alpha mode) or the
    summed weight clipped to 1 (normalised); ``pairs``: (pixel, splat) pairs composited;
    ``projection``: the splats as projected (when asked for: optimisation reads the gradient of
    their image-space centres)."""

    image: torch.Tensor
    coverage: torch.Tensor
    pairs: int
    projection: Projected | None = None


def gaussians_from_splats(splats: Splats, colours: np.ndarray | None = None, dtype=torch.float32,
                          spherical_harmonics: bool = True) -> Gaussians:
    """Tensors of ``splats``; ``colours`` (N, C) replaces their own colour when given, else their
    SH (all degrees when ``spherical_harmonics``, the DC term alone otherwise)."""
    if colours is None:
        coefficients = np.concatenate([splats.sh_dc[:, None], splats.sh_rest], axis=1)
        colours = coefficients if spherical_harmonics else coefficients[:, :1]
    tensor = lambda values: torch.as_tensor(np.asarray(values, dtype=np.float64), dtype=dtype)  # noqa: E731
    return Gaussians(tensor(splats.centres), tensor(splats.log_scales), tensor(splats.quaternions),
                     tensor(splats.opacity_logits), tensor(colours), splats.antialiased)


def low_pass_of(mode: str) -> float:
    """The low-pass filter (px², added to every projected covariance) ``render`` uses in ``mode``."""
    return LOW_PASS if mode == "alpha" else SIGMA_P ** 2


def project(gaussians: Gaussians, camera: Camera, low_pass: float = LOW_PASS) -> Projected:
    """EWA projection of every splat through ``camera`` (see the module)."""
    dtype = gaussians.means.dtype
    view = torch.as_tensor(camera.world_to_camera, dtype=dtype)
    rotation, translation = view[:3, :3], view[:3, 3]
    means = gaussians.means @ rotation.T + translation
    sigma = covariance(gaussians.quaternions, torch.exp(gaussians.log_scales))
    sigma = small_matmul(small_matmul(rotation, sigma), rotation.T)
    k = camera.intrinsics
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    x, y, z = means.unbind(-1)
    zero = torch.zeros_like(z)
    if camera.model == "pinhole":
        safe = torch.where(z > camera.near, z, torch.ones_like(z))
        # 3DGS evaluates the Jacobian at the centre clamped to 15 % of the image beyond its edges
        margin_x, margin_y = 0.15 * camera.width / fx, 0.15 * camera.height / fy
        tx = safe * torch.clamp(x / safe, -cx / fx - margin_x, (camera.width - cx) / fx + margin_x)
        ty = safe * torch.clamp(y / safe, -cy / fy - margin_y, (camera.height - cy) / fy + margin_y)
        jacobian = torch.stack([fx / safe, zero, -fx * tx / safe ** 2, zero, fy / safe, -fy * ty / safe ** 2], -1).reshape(-1, 2, 3)
        means2d = torch.stack([fx * x / safe + cx, fy * y / safe + cy], -1)
        in_front = z > camera.near
    else:
        jacobian = torch.tensor([[fx, 0.0, 0.0], [0.0, fy, 0.0]], dtype=dtype).expand(len(z), 2, 3)
        means2d = torch.stack([fx * x + cx, fy * y + cy], -1)
        in_front = z > 0
    undilated = small_matmul(small_matmul(jacobian, sigma), jacobian.transpose(-1, -2))
    covariances2d = undilated + low_pass * torch.eye(2, dtype=dtype)
    a, b, c = covariances2d[:, 0, 0], covariances2d[:, 0, 1], covariances2d[:, 1, 1]
    determinant = (a * c - b * b).clamp_min(1e-12)
    before = undilated[:, 0, 0] * undilated[:, 1, 1] - undilated[:, 0, 1] * undilated[:, 1, 0]
    compensations = torch.sqrt(torch.clamp_min(before / determinant, 0.0))
    conics = torch.stack([c / determinant, -b / determinant, a / determinant], -1)
    with torch.no_grad():
        radii = torch.ceil(TRUNCATION * torch.sqrt(torch.stack([a, c], -1).clamp_min(0)))
        visible = (in_front & (means2d[:, 0] + radii[:, 0] > 0) & (means2d[:, 0] - radii[:, 0] < camera.width)
                   & (means2d[:, 1] + radii[:, 1] > 0) & (means2d[:, 1] - radii[:, 1] < camera.height)
                   & torch.isfinite(means2d).all(-1))
        radii = torch.where(visible[:, None], radii, torch.zeros_like(radii)).to(torch.int64)
    return Projected(means2d, conics, z, radii, covariances2d, compensations)


def evaluate_colours(gaussians: Gaussians, camera: Camera) -> torch.Tensor:
    """(N, C) colours for ``camera``: the colours as given, or the SH evaluated for each splat's
    direction from the camera centre (3DGS's basis, + 0.5, clipped at 0)."""
    colours = gaussians.colours
    if colours.dim() == 2:
        return colours
    centre = torch.as_tensor(camera.centre, dtype=gaussians.means.dtype)
    if camera.model == "orthographic":
        forward = torch.as_tensor(camera.world_to_camera[2, :3], dtype=gaussians.means.dtype)
        directions = forward.expand_as(gaussians.means)
    else:
        directions = gaussians.means.detach() - centre
    return torch.clamp_min(spherical_harmonics(colours, directions) + 0.5, 0.0)


def spherical_harmonics(coefficients: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """(N, M, C) real SH coefficients (M = (degree + 1)², 3DGS's basis and signs) at unit
    ``directions`` (N, 3) (normalised here) → (N, C)."""
    count = coefficients.shape[1]
    if count not in (1, 4, 9, 16):
        raise InputError(None, f"{count} SH coefficients per channel: not 1, 4, 9 or 16")
    d = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    result = 0.28209479177387814 * coefficients[:, 0]
    if count > 1:
        result = result - SH_C1 * y * coefficients[:, 1] + SH_C1 * z * coefficients[:, 2] - SH_C1 * x * coefficients[:, 3]
    if count > 4:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        basis = (SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz, SH_C2[4] * (xx - yy))
        result = result + sum(term * coefficients[:, 4 + index] for index, term in enumerate(basis))
    if count > 9:
        basis = (SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                 SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                 SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy))
        result = result + sum(term * coefficients[:, 9 + index] for index, term in enumerate(basis))
    return result


@torch_threads
def render(gaussians: Gaussians, camera: Camera, mode: str = "alpha", background=None,
           max_splats: int = 12, progress: Callable[[int, int], None] | None = None,
           keep_projection: bool = False) -> Render:
    """Render ``gaussians`` through ``camera`` (see the module); ``background`` (C,) defaults to 0
    in alpha mode's transmittance term and to NaN (no splat: unknown, not black) in the normalised
    mode; ``progress(bands done, bands)`` after each band of rows; ``keep_projection``: the
    result keeps the projected splats."""
    if mode not in RENDER_MODES:
        raise InputError(None, f"unknown render mode {mode!r} (use {', '.join(RENDER_MODES)})")
    projected = project(gaussians, camera, low_pass_of(mode))
    colours = evaluate_colours(gaussians, camera)
    opacity = torch.sigmoid(gaussians.opacity_logits)
    if gaussians.antialiased:
        opacity = opacity * projected.compensations
    channels, dtype = colours.shape[1], colours.dtype
    if background is None:
        background = torch.zeros(channels, dtype=dtype) if mode == "alpha" else torch.full((channels,), float("nan"), dtype=dtype)
    background = torch.as_tensor(background, dtype=dtype).reshape(channels)
    if mode == "alpha":
        projected = projected._replace(radii=_alpha_reach(projected, opacity))
    visible = torch.nonzero(projected.radii[:, 0] > 0).squeeze(1)
    order = visible[torch.argsort(projected.depths.detach()[visible], stable=True)]       # nearest first
    if not len(order):
        image = background.expand(camera.height, camera.width, channels).clone()
        coverage = torch.zeros((camera.height, camera.width), dtype=dtype)
        return Render(image, coverage, 0, projected if keep_projection else None)
    image, coverage, pairs = composite(projected.means2d[order], projected.conics[order], opacity[order],
                                       colours[order], background, projected.radii[order], camera.width,
                                       camera.height, mode, max_splats, progress)
    return Render(image, coverage, pairs, projected if keep_projection else None)


def _alpha_reach(projected: Projected, opacity: torch.Tensor) -> torch.Tensor:
    """(N, 2) box half-widths, px, within which a splat can reach α ≥ 1/255: o exp(−½ r²) ≥ 1/255
    holds up to r = √(2 ln(255 o)) σ, less than 3σ when o < 0.35 (and nowhere when o < 1/255), so
    these boxes drop only pairs that alpha compositing skips anyway — the same image, fewer pairs."""
    with torch.no_grad():
        reach = torch.sqrt(torch.clamp_min(2 * torch.log(opacity.detach() / MIN_ALPHA), 0.0)).clamp_max(TRUNCATION)
        sigma = torch.sqrt(torch.stack([projected.covariances2d[:, 0, 0], projected.covariances2d[:, 1, 1]], -1)
                           .detach().clamp_min(0))
        radii = torch.ceil(reach[:, None] * sigma).to(torch.int64)
        return torch.where((projected.radii > 0).all(-1, keepdim=True) & (reach[:, None] > 0), radii,
                           torch.zeros_like(radii))
