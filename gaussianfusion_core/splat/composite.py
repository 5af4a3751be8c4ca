"""Compositing of projected splats into pixels: tile binning and the compositing loops, compiled.

The rasteriser's second half (``rasterise`` projects; this module composites), written as loops
over each pixel's depth-sorted splats, the way 3DGS's CUDA rasteriser is written, and compiled for
the CPU with numba (already installed by umap-learn); a torch ``autograd.Function`` wraps it, with
a hand-written backward pass, so everything upstream (projection, SH, opacity) stays in torch.

1. **Binning**: the image is cut into ``TILE`` × ``TILE`` px tiles; each splat, nearest first, is
   listed in every tile its footprint box touches (a counting sort, so each tile's list keeps depth
   order). Memory: one entry per (tile, splat) pair.
2. **Forward**, tiles in parallel: each tile walks its list nearest first, each splat over the
   tile's pixels inside its box (pixel centres at x + 0.5, y + 0.5), so every pixel meets its
   splats in depth order; a pixel skips a splat whose 3σ ellipse misses it (power ½ dᵀ Σ₂D⁻¹ d >
   4.5, the method's truncation), and stops once it is done, the tile once all its pixels are:
   - ``alpha`` (3DGS): αᵢ = min(0.99, oᵢ exp(−power)), skipped when α < 1/255;
     C = Σ cᵢ αᵢ Tᵢ + T_end · background, Tᵢ = Πⱼ<ᵢ (1 − αⱼ), stopping before the splat that
     would take T below 1e-4 (3DGS's early termination); coverage = 1 − T_end;
   - ``normalised`` (the method's Eq. 4.11): C = Σ wᵢ cᵢ / Σ wᵢ, wᵢ = oᵢ exp(−power), over the
     first ``max_splats`` splats holding the pixel; background where none does; coverage = min(Σ w, 1).
3. **Backward**: the same walk again, back to front in alpha mode (Tᵢ recovered as
   Tᵢ₊₁ / (1 − αᵢ), as 3DGS does), giving the gradient of image and coverage with respect to the
   2D centres, conics, opacities, colours and background. Each (tile, splat) pair accumulates in
   its own slot, pixel by pixel in a fixed order, and the slots are summed per splat in pair order:
   the gradient is the same bytes on every run, whatever the thread schedule.

Arrays: ``means2d`` (V, 2) px, ``conics`` (V, 3) the upper triangle (a, b, c) of Σ₂D⁻¹,
``opacity`` (V,), ``colours`` (V, C), ``radii`` (V, 2) int px, V the visible splats nearest
first; all float arrays of one dtype (float32 or float64: colours are summed in it, transmittance
and weight sums in float64).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

TILE = 16               # px
MAX_ALPHA, MIN_ALPHA, MIN_TRANSMITTANCE = 0.99, 1 / 255, 1e-4
TRUNCATION = 3.0        # σ: footprints end at the 3σ ellipse
MAX_POWER = 0.5 * TRUNCATION ** 2
CHUNK = 4               # tiles handed to a thread at a time (the image's tiles cost unevenly)
ALPHA, NORMALISED = 0, 1


@numba.njit(cache=True)
def _bin(means2d, radii, tiles_x, tiles_y):
    """(tile_starts (T + 1,), pair_splats (P,)): the splats of tile t, nearest first, are
    ``pair_splats[tile_starts[t]:tile_starts[t + 1]]``."""
    count = len(means2d)
    boxes = np.empty((count, 4), np.int64)
    counts = np.zeros(tiles_x * tiles_y + 1, np.int64)
    for s in range(count):
        x0 = max(int(np.floor((means2d[s, 0] - radii[s, 0]) / TILE)), 0)
        x1 = min(int(np.floor((means2d[s, 0] + radii[s, 0]) / TILE)), tiles_x - 1)
        y0 = max(int(np.floor((means2d[s, 1] - radii[s, 1]) / TILE)), 0)
        y1 = min(int(np.floor((means2d[s, 1] + radii[s, 1]) / TILE)), tiles_y - 1)
        boxes[s, 0], boxes[s, 1], boxes[s, 2], boxes[s, 3] = x0, x1, y0, y1
        for ty in range(y0, y1 + 1):
            for tx in range(x0, x1 + 1):
                counts[ty * tiles_x + tx + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    pair_splats = np.empty(starts[-1], np.int64)
    for s in range(count):
        for ty in range(boxes[s, 2], boxes[s, 3] + 1):
            for tx in range(boxes[s, 0], boxes[s, 1] + 1):
                tile = ty * tiles_x + tx
                pair_splats[fill[tile]] = s
                fill[tile] += 1
    return starts, pair_splats


@numba.njit(cache=True, inline="always")
def _span(centre, radius, low, high):
    """First and last pixel in ``low`` .. ``high`` whose centre lies within ``radius`` of ``centre``."""
    return max(low, int(np.ceil(centre - radius - 0.5))), min(high, int(np.floor(centre + radius - 0.5)))


@numba.njit(cache=True, inline="always")
def _power(conic, dx, dy):
    """½ dᵀ Σ₂D⁻¹ d for the conic (a, b, c)."""
    return 0.5 * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy


@numba.njit(cache=True, parallel=True)
def _forward(starts, pair_splats, means2d, conics, opacity, colours, background, radii, width, height, tiles_x,
             first_tile, last_tile, mode, max_splats, image, coverage, state, ends, pairs):
    """Composite tiles ``first_tile`` .. ``last_tile`` − 1 into ``image`` (H, W, C) and ``coverage``
    (H, W); per pixel ``state`` (T_end in alpha mode, Σ w in normalised) and ``ends`` (the pair
    index after the last one used); ``pairs`` (tiles,) the pairs composited per tile. Each tile
    walks its splats nearest first, each over the tile's pixels inside its box, pixels that are
    done (terminated, or holding ``max_splats``) skipped, the tile left once all are done."""
    channels = colours.shape[1]
    for tile in numba.prange(first_tile, last_tile):
        top, left = (tile // tiles_x) * TILE, (tile % tiles_x) * TILE
        bottom, right = min(top + TILE, height) - 1, min(left + TILE, width) - 1
        pixels = (bottom - top + 1) * (right - left + 1)
        summed = np.zeros((TILE, TILE, channels), colours.dtype)
        transmittance, total = np.ones((TILE, TILE)), np.zeros((TILE, TILE))
        used, end = np.zeros((TILE, TILE), np.int64), np.full((TILE, TILE), starts[tile])
        done = np.zeros((TILE, TILE), np.bool_)
        finished, used_pairs = 0, 0
        for j in range(starts[tile], starts[tile + 1]):
            s = pair_splats[j]
            x0, x1 = _span(means2d[s, 0], radii[s, 0], left, right)
            y0, y1 = _span(means2d[s, 1], radii[s, 1], top, bottom)
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    u, v = y - top, x - left
                    if done[u, v]:
                        continue
                    power = _power(conics[s], x + 0.5 - means2d[s, 0], y + 0.5 - means2d[s, 1])
                    if power > MAX_POWER:
                        continue
                    weight = opacity[s] * np.exp(-power)
                    if mode == ALPHA:
                        alpha = min(MAX_ALPHA, weight)
                        if alpha < MIN_ALPHA:
                            continue
                        after = transmittance[u, v] * (1 - alpha)
                        if after < MIN_TRANSMITTANCE:
                            done[u, v] = True
                            finished += 1
                            continue
                        for k in range(channels):
                            summed[u, v, k] += colours[s, k] * alpha * transmittance[u, v]
                        transmittance[u, v] = after
                    else:
                        for k in range(channels):
                            summed[u, v, k] += colours[s, k] * weight
                        total[u, v] += weight
                    used[u, v] += 1
                    end[u, v] = j + 1
                    if mode == NORMALISED and used[u, v] == max_splats:
                        done[u, v] = True
                        finished += 1
            if finished == pixels:
                break
        for y in range(top, bottom + 1):
            for x in range(left, right + 1):
                u, v = y - top, x - left
                used_pairs += used[u, v]
                ends[y, x] = end[u, v]
                if mode == ALPHA:
                    state[y, x] = transmittance[u, v]
                    coverage[y, x] = 1 - transmittance[u, v]
                    for k in range(channels):
                        image[y, x, k] = summed[u, v, k] + transmittance[u, v] * background[k]
                else:
                    state[y, x] = total[u, v]
                    coverage[y, x] = min(total[u, v], 1.0)
                    for k in range(channels):
                        image[y, x, k] = summed[u, v, k] / total[u, v] if total[u, v] > 0 else background[k]
        pairs[tile] = used_pairs


@numba.njit(cache=True, parallel=True)
def _backward(starts, pair_splats, means2d, conics, opacity, colours, background, radii, width, height, tiles_x,
              mode, image, state, ends, grad_image, grad_coverage, pair_grads, grad_background):
    """Per (tile, splat) pair, ``pair_grads`` (P, 6 + C): ∂L/∂ (x, y, a, b, c, o, colours…) summed
    over the tile's pixels; ``grad_background`` (H, W, C) per pixel. Each tile walks its splats
    back to front (alpha) over the pixels that used them (pair index < the pixel's end)."""
    channels = colours.shape[1]
    tiles = len(starts) - 1
    for tile in numba.prange(tiles):
        top, left = (tile // tiles_x) * TILE, (tile % tiles_x) * TILE
        bottom, right = min(top + TILE, height) - 1, min(left + TILE, width) - 1
        after_colour = np.zeros((TILE, TILE, channels), colours.dtype)
        transmittance = np.ones((TILE, TILE))
        last = starts[tile]
        for y in range(top, bottom + 1):
            for x in range(left, right + 1):
                u, v = y - top, x - left
                last = max(last, ends[y, x])
                for k in range(channels):
                    if mode == ALPHA:
                        grad_background[y, x, k] = grad_image[y, x, k] * state[y, x]
                        after_colour[u, v, k] = state[y, x] * background[k]
                    else:
                        grad_background[y, x, k] = grad_image[y, x, k] if state[y, x] == 0 else 0.0
                transmittance[u, v] = state[y, x]
        for step in range(last - starts[tile]):
            j = last - 1 - step if mode == ALPHA else starts[tile] + step
            s = pair_splats[j]
            x0, x1 = _span(means2d[s, 0], radii[s, 0], left, right)
            y0, y1 = _span(means2d[s, 1], radii[s, 1], top, bottom)
            for y in range(y0, y1 + 1):
                for x in range(x0, x1 + 1):
                    if j >= ends[y, x]:
                        continue
                    dx, dy = x + 0.5 - means2d[s, 0], y + 0.5 - means2d[s, 1]
                    power = _power(conics[s], dx, dy)
                    if power > MAX_POWER:
                        continue
                    gaussian = np.exp(-power)
                    weight = opacity[s] * gaussian
                    u, v = y - top, x - left
                    if mode == ALPHA:
                        alpha = min(MAX_ALPHA, weight)
                        if alpha < MIN_ALPHA:
                            continue
                        before = transmittance[u, v] / (1 - alpha)            # T before this splat
                        grad_alpha = grad_coverage[y, x] * state[y, x] / (1 - alpha)
                        for k in range(channels):
                            grad_alpha += grad_image[y, x, k] * (colours[s, k] * before
                                                                 - after_colour[u, v, k] / (1 - alpha))
                            pair_grads[j, 6 + k] += grad_image[y, x, k] * alpha * before
                            after_colour[u, v, k] += colours[s, k] * alpha * before
                        transmittance[u, v] = before
                        if weight < MAX_ALPHA:
                            _chain(pair_grads, j, grad_alpha * gaussian, -grad_alpha * weight, dx, dy, conics[s])
                    else:
                        total = state[y, x]
                        grad_weight = grad_coverage[y, x] * (1.0 if total < 1 else 0.0)
                        for k in range(channels):
                            grad_weight += grad_image[y, x, k] * (colours[s, k] - image[y, x, k]) / total
                            pair_grads[j, 6 + k] += grad_image[y, x, k] * weight / total
                        _chain(pair_grads, j, grad_weight * gaussian, -grad_weight * weight, dx, dy, conics[s])


@numba.njit(cache=True, inline="always")
def _chain(pair_grads, j, grad_opacity, grad_power, dx, dy, conic):
    """Add a pair's ∂L/∂o and, through power = ½(a dx² + c dy²) + b dx dy, ∂L/∂(centre, conic)."""
    pair_grads[j, 0] -= grad_power * (conic[0] * dx + conic[1] * dy)
    pair_grads[j, 1] -= grad_power * (conic[1] * dx + conic[2] * dy)
    pair_grads[j, 2] += grad_power * 0.5 * dx * dx
    pair_grads[j, 3] += grad_power * dx * dy
    pair_grads[j, 4] += grad_power * 0.5 * dy * dy
    pair_grads[j, 5] += grad_opacity


@numba.njit(cache=True)
def _per_splat(pair_splats, pair_grads, count):
    """(V, 6 + C): the pairs' gradients summed per splat, in pair order."""
    grads = np.zeros((count, pair_grads.shape[1]), pair_grads.dtype)
    for j in range(len(pair_splats)):
        grads[pair_splats[j]] += pair_grads[j]
    return grads


class Composited(torch.autograd.Function):
    """(means2d, conics, opacity, colours, background) → (image (H, W, C), coverage (H, W), pairs
    composited); differentiable in the five tensors (see the module)."""

    @staticmethod
    def forward(ctx, means2d, conics, opacity, colours, background, radii, width, height, mode, max_splats,
                progress):
        arrays = [t.detach().contiguous().numpy() for t in (means2d, conics, opacity, colours, background)]
        arrays.append(radii.contiguous().numpy())
        tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
        starts, pair_splats = _bin(arrays[0], arrays[5], tiles_x, tiles_y)
        dtype, channels = arrays[3].dtype, arrays[3].shape[1]
        image = np.empty((height, width, channels), dtype)
        coverage, state = np.empty((height, width), dtype), np.empty((height, width), dtype)
        ends, pairs = np.empty((height, width), np.int64), np.zeros(tiles_x * tiles_y, np.int64)
        code = ALPHA if mode == "alpha" else NORMALISED
        band = 4 * tiles_x
        for first in range(0, tiles_x * tiles_y, band):
            with numba.parallel_chunksize(CHUNK):
                _forward(starts, pair_splats, *arrays, width, height, tiles_x, first, min(first + band, len(pairs)),
                         code, max_splats, image, coverage, state, ends, pairs)
            if progress:
                progress(first // band + 1, -(-tiles_y // 4))
        ctx.save_for_backward(means2d, conics, opacity, colours, background, radii)
        ctx.kept = (starts, pair_splats, image, state, ends, width, height, tiles_x, code)
        image, coverage = torch.from_numpy(image), torch.from_numpy(coverage)
        return image, coverage, int(pairs.sum())

    @staticmethod
    def backward(ctx, grad_image, grad_coverage, _):
        starts, pair_splats, image, state, ends, width, height, tiles_x, code = ctx.kept
        arrays = [t.detach().contiguous().numpy() for t in ctx.saved_tensors]
        dtype, channels = arrays[3].dtype, arrays[3].shape[1]
        grad_image = np.ascontiguousarray(grad_image.numpy(), dtype)
        grad_coverage = np.ascontiguousarray(grad_coverage.numpy(), dtype)
        pair_grads = np.zeros((len(pair_splats), 6 + channels), dtype)
        grad_background = np.empty((height, width, channels), dtype)
        with numba.parallel_chunksize(CHUNK):
            _backward(starts, pair_splats, *arrays, width, height, tiles_x, code, image, state, ends, grad_image,
                      grad_coverage, pair_grads, grad_background)
        grads = torch.from_numpy(_per_splat(pair_splats, pair_grads, len(arrays[0])))
        return (grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, 6:],
                torch.from_numpy(grad_background).sum((0, 1)), None, None, None, None, None, None)


def composite(means2d: torch.Tensor, conics: torch.Tensor, opacity: torch.Tensor, colours: torch.Tensor,
              background: torch.Tensor, radii: torch.Tensor, width: int, height: int, mode: str,
              max_splats: int = 12, progress=None) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Image (H, W, C), coverage (H, W) and the pairs composited, for the visible splats nearest
    first (see the module); ``progress(bands done, bands)`` after each band of four tile rows."""
    return Composited.apply(means2d, conics, opacity, colours, background, radii, width, height, mode,
                            max_splats, progress)


def compile_kernels() -> None:
    """Compile the loops for float32 and float64, both modes, forward and backward (numba caches
    them beside this module, so later processes load them in a fraction of a second; ``make
    install`` calls this once)."""
    for dtype in (torch.float32, torch.float64):
        means2d = torch.tensor([[8.0, 8.0], [20.0, 9.0], [9.0, 22.0]], dtype=dtype, requires_grad=True)
        conics = torch.tensor([[0.05, 0.01, 0.04]] * 3, dtype=dtype)
        opacity, colours = torch.full((3,), 0.8, dtype=dtype), torch.rand(3, 2, dtype=dtype)
        for mode in ("alpha", "normalised"):
            image, coverage, _ = composite(means2d, conics, opacity, colours, torch.zeros(2, dtype=dtype),
                                           torch.full((3, 2), 12), 32, 32, mode)
            (image.sum() + coverage.sum()).backward()

