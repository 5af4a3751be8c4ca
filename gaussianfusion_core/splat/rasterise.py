"""The rasteriser: splats → an image through a camera, in torch on the CPU, differentiable.

1. **Projection** (EWA splatting, Zwicker et al. 2002, as 3DGS does it): centres into the camera,
   covariances by W Σ Wᵀ, then by the projection's Jacobian J (pinhole, at the centre; constant
   for orthographic) to the image: Σ₂D = J W Σ Wᵀ Jᵀ + s² I, with s² = 0.3 px² for alpha
   compositing (3DGS's low-pass filter) and s = σp = 1.8 px for the normalised mode. Splats
   behind ``near`` or whose 3σ footprint misses the image are culled.
2. **Binning**: each splat's footprint, its 3σ box clipped to the image (in alpha mode, the
   smaller box where α can still reach 1/255), is cut into the bands of ``BAND_ROWS`` image rows
   it touches, and each of its rows into the run of pixels inside its ellipse; every (pixel, splat)
   pair of a band is listed, and the
   pairs sorted by pixel and, within a pixel, by depth (splats sorted by depth once and their pairs
   listed in that order, so one stable sort by pixel does it). Pairs outside the 3σ ellipse are
   dropped (the method's truncation).
3. **Compositing** along each pixel's sorted pairs, vectorised over all pairs of a band:
   - ``alpha`` (3DGS): αᵢ = min(0.99, oᵢ exp(−½ dᵀ Σ₂D⁻¹ d)), pairs with α < 1/255 skipped,
     C = Σ cᵢ αᵢ Tᵢ + T_end · background with Tᵢ = Πⱼ<ᵢ (1 − αⱼ) (a segmented cumulative sum of
     log(1 − α) in float64), stopping before the splat that would take T below 1e-4 (3DGS's early
     termination);
   - ``normalised`` (the method's Eq. 4.11): C = Σ wᵢ cᵢ / Σ wᵢ, wᵢ = oᵢ exp(−½ dᵀ Σ₂D⁻¹ d), over the
     ``max_splats`` (12) nearest splats of the pixel; a pixel no splat reaches takes the background.

Colours are any number of channels per splat (RGB, or °C for thermal), or spherical harmonics
evaluated for each splat's viewing direction (degrees 0–3, 3DGS's real basis and + 0.5 offset).
Memory is proportional to the pairs of one band, never to pixels × splats.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import torch

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.splat.camera import Camera
from gaussianfusion_core.splat.gaussians import RENDER_MODES, Splats, covariance

BAND_ROWS = 64
LOW_PASS = 0.3          # px², 3DGS's dilation of every projected covariance (alpha mode)
SIGMA_P = 1.8           # px, the method's footprint floor (normalised mode)
MAX_ALPHA, MIN_ALPHA, MIN_TRANSMITTANCE = 0.99, 1 / 255, 1e-4
TRUNCATION = 3.0        # σ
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


def project(gaussians: Gaussians, camera: Camera, low_pass: float = LOW_PASS) -> Projected:
    """EWA projection of every splat through ``camera`` (see the module)."""
    dtype = gaussians.means.dtype
    view = torch.as_tensor(camera.world_to_camera, dtype=dtype)
    rotation, translation = view[:3, :3], view[:3, 3]
    means = gaussians.means @ rotation.T + translation
    sigma = covariance(gaussians.quaternions, torch.exp(gaussians.log_scales))
    sigma = rotation @ sigma @ rotation.T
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
    undilated = jacobian @ sigma @ jacobian.transpose(-1, -2)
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


def render(gaussians: Gaussians, camera: Camera, mode: str = "alpha", background=None,
           max_splats: int = 12, progress: Callable[[int, int], None] | None = None,
           keep_projection: bool = False) -> Render:
    """Render ``gaussians`` through ``camera`` (see the module); ``background`` (C,) defaults to 0
    in alpha mode's transmittance term and to NaN (no splat: unknown, not black) in the normalised
    mode; ``progress(bands done, bands)`` after each band of rows; ``keep_projection``: the
    result keeps the projected splats."""
    if mode not in RENDER_MODES:
        raise InputError(None, f"unknown render mode {mode!r} (use {', '.join(RENDER_MODES)})")
    projected = project(gaussians, camera, LOW_PASS if mode == "alpha" else SIGMA_P ** 2)
    colours = evaluate_colours(gaussians, camera)
    opacity = torch.sigmoid(gaussians.opacity_logits)
    if gaussians.antialiased:
        opacity = opacity * projected.compensations
    channels, dtype = colours.shape[1], colours.dtype
    if background is None:
        background = torch.zeros(channels, dtype=dtype) if mode == "alpha" else torch.full((channels,), float("nan"), dtype=dtype)
    background = torch.as_tensor(background, dtype=dtype).reshape(channels)
    width, height = camera.width, camera.height
    if mode == "alpha":
        projected = projected._replace(radii=_alpha_reach(projected, opacity))
    visible = torch.nonzero(projected.radii[:, 0] > 0).squeeze(1)
    order = visible[torch.argsort(projected.depths.detach()[visible], stable=True)]       # nearest first
    ordered = _DepthOrdered.of(projected, opacity, order)
    bands, total_pairs = [], 0
    for top in range(0, height, BAND_ROWS):
        rows = min(BAND_ROWS, height - top)
        pixel, splat = _band_pairs(ordered, top, rows, width, mode)
        band_image, band_coverage = _composite(projected, opacity, colours, pixel, splat, top, rows, width, mode,
                                               background, max_splats)
        total_pairs += len(pixel)
        bands.append((band_image, band_coverage))
        if progress:
            progress(len(bands), -(-height // BAND_ROWS))
    return Render(torch.cat([band for band, _ in bands]), torch.cat([coverage for _, coverage in bands]), total_pairs,
                  projected if keep_projection else None)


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


class _DepthOrdered(NamedTuple):
    """The visible splats nearest first: their indices and what binning reads of them (no grad)."""

    splats: torch.Tensor
    centre: torch.Tensor
    radii: torch.Tensor
    conic: torch.Tensor
    opacity: torch.Tensor

    @classmethod
    def of(cls, projected: Projected, opacity: torch.Tensor, order: torch.Tensor) -> "_DepthOrdered":
        return cls(order, projected.means2d.detach()[order], projected.radii[order],
                   projected.conics.detach()[order], opacity.detach()[order])


def _band_pairs(ordered: _DepthOrdered, top: int, rows: int, width: int, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixel index in the band, splat) of every pair whose pixel lies in the splat's 3σ ellipse
    (and, in alpha mode, whose α reaches 1/255), sorted by pixel then depth. Each splat is cut
    into the image rows its box crosses, each row into the run of pixels inside its ellipse (a
    quadratic in x), and the run listed; pairs are listed splat by splat in depth order, so one
    stable sort by pixel (int32 keys) orders them."""
    with torch.no_grad():
        centre, radii = ordered.centre, ordered.radii
        touches = (centre[:, 1] + radii[:, 1] >= top) & (centre[:, 1] - radii[:, 1] < top + rows)
        splats, centre, radii = ordered.splats[touches], centre[touches], radii[touches]
        conic, opacity = ordered.conic[touches], ordered.opacity[touches]
        level = torch.full_like(centre[:, 0], 0.5 * TRUNCATION ** 2)       # the largest power kept
        if mode == "alpha":
            level = torch.minimum(level, torch.log(opacity / MIN_ALPHA))
        y0 = torch.clamp(torch.floor(centre[:, 1] - radii[:, 1]), top, top + rows - 1).to(torch.int32)
        y1 = torch.clamp(torch.ceil(centre[:, 1] + radii[:, 1]), top, top + rows - 1).to(torch.int32)
        # rows of each splat's box …
        row_counts = y1 - y0 + 1
        row_owner = torch.repeat_interleave(torch.arange(len(splats), dtype=torch.int32), row_counts)
        first_row = torch.cumsum(row_counts, 0, dtype=torch.int32) - row_counts
        row_y = y0[row_owner] + torch.arange(len(row_owner), dtype=torch.int32) - first_row[row_owner]
        # … and the run of pixel centres x + 0.5 where ½(a dx² + 2b dx dy + c dy²) ≤ level on each
        a, b, c = conic[row_owner, 0], conic[row_owner, 1], conic[row_owner, 2]
        dy = row_y.to(a.dtype) + 0.5 - centre[row_owner, 1]
        half = torch.sqrt(torch.clamp_min(b * b * dy * dy - a * (c * dy * dy - 2 * level[row_owner]), 0.0)) / a
        middle = centre[row_owner, 0] - b * dy / a - 0.5
        margin = 1e-3                                                      # px: the exact test below decides
        x0 = torch.clamp(torch.ceil(middle - half - margin), 0, width).to(torch.int32)
        x1 = torch.clamp(torch.floor(middle + half + margin), -1, width - 1).to(torch.int32)
        run = torch.clamp_min(x1 - x0 + 1, 0)
        pair_row = torch.repeat_interleave(torch.arange(len(row_owner), dtype=torch.int32), run)
        first_pixel = torch.cumsum(run, 0, dtype=torch.int32) - run
        px = x0[pair_row] + torch.arange(len(pair_row), dtype=torch.int32) - first_pixel[pair_row]
        py, owner = row_y[pair_row], row_owner[pair_row]
        delta_x, delta_y = px.to(a.dtype) + 0.5 - centre[owner, 0], py.to(a.dtype) + 0.5 - centre[owner, 1]
        power = 0.5 * (conic[owner, 0] * delta_x ** 2 + conic[owner, 2] * delta_y ** 2) + conic[owner, 1] * delta_x * delta_y
        kept = power <= 0.5 * TRUNCATION ** 2
        if mode == "alpha":
            kept &= opacity[owner] * torch.exp(-power) >= MIN_ALPHA
        pixel, owner = ((py - top) * width + px)[kept], owner[kept]
        by_pixel = torch.argsort(pixel, stable=True)
        return pixel[by_pixel].to(torch.int64), splats[owner[by_pixel].to(torch.int64)]


def _composite(projected: Projected, opacity: torch.Tensor, colours: torch.Tensor, pixel: torch.Tensor,
               splat: torch.Tensor, top: int, rows: int, width: int, mode: str, background: torch.Tensor,
               max_splats: int) -> tuple[torch.Tensor, torch.Tensor]:
    channels, dtype, size = colours.shape[1], colours.dtype, rows * width
    px = (pixel % width).to(dtype) + 0.5
    py = (pixel // width + top).to(dtype) + 0.5
    delta_x, delta_y = px - projected.means2d[splat, 0], py - projected.means2d[splat, 1]
    conic = projected.conics[splat]
    power = 0.5 * (conic[:, 0] * delta_x ** 2 + conic[:, 2] * delta_y ** 2) + conic[:, 1] * delta_x * delta_y
    gaussian = torch.exp(-power) * opacity[splat]
    if mode == "alpha":
        alpha = torch.clamp_max(gaussian, MAX_ALPHA)
        log_pass = torch.log1p(-alpha.to(torch.float64))
        cumulative = torch.cumsum(log_pass, 0)
        first = _segment_starts(pixel)
        segment = torch.cumsum(first.to(torch.int64), 0) - 1
        log_after = cumulative - (cumulative - log_pass)[first][segment]      # log T after this pair
        included = (log_after.detach() >= np.log(MIN_TRANSMITTANCE))
        transmittance_before = torch.exp(log_after - log_pass).to(dtype)
        weight = torch.where(included, alpha * transmittance_before, torch.zeros_like(alpha))
        image = torch.zeros((size, channels), dtype=dtype).index_add(0, pixel, weight[:, None] * colours[splat])
        covered = torch.zeros(size, dtype=dtype).index_add(0, pixel, weight)
        image = image + (1 - covered)[:, None] * background
        coverage = covered
    else:
        position = _rank_in_segment(pixel)
        weight = torch.where(position < max_splats, gaussian, torch.zeros_like(gaussian))
        total = torch.zeros(size, dtype=dtype).index_add(0, pixel, weight)
        summed = torch.zeros((size, channels), dtype=dtype).index_add(0, pixel, weight[:, None] * colours[splat])
        reached = total > 0
        image = torch.where(reached[:, None], summed / torch.where(reached, total, torch.ones_like(total))[:, None],
                            background.expand(size, channels))
        coverage = torch.clamp_max(total, 1.0)
    return image.reshape(rows, width, channels), coverage.reshape(rows, width)


def _segment_starts(pixel: torch.Tensor) -> torch.Tensor:
    """(M,) bool: the first pair of each pixel in pixel-sorted pairs."""
    starts = torch.ones(len(pixel), dtype=torch.bool)
    if len(pixel) > 1:
        starts[1:] = pixel[1:] != pixel[:-1]
    return starts


def _rank_in_segment(pixel: torch.Tensor) -> torch.Tensor:
    """(M,) each pair's position among its pixel's pairs (0 = nearest) in pixel-sorted pairs."""
    starts = _segment_starts(pixel)
    first_of_segment = torch.nonzero(starts).squeeze(1)
    return torch.arange(len(pixel)) - first_of_segment[torch.cumsum(starts.to(torch.int64), 0) - 1]
