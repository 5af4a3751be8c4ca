"""Splat files by suffix: ``.ply`` (standard 3DGS PLY, ``ply``) and ``.spz`` (Niantic SPZ, ``spz``),
and renders written as PNG (RGB, with coverage as the alpha channel so that where no splat is
shows as transparent, never as a colour)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.splat.gaussians import Splats
from gaussianfusion_core.splat.ply import read_splats_ply, write_splats_ply
from gaussianfusion_core.splat.spz import read_splats_spz, write_splats_spz

#: suffix → (reader, writer)
SPLAT_FORMATS = {".ply": (read_splats_ply, write_splats_ply), ".spz": (read_splats_spz, write_splats_spz)}


def _format(path: Path):
    suffix = Path(path).suffix.lower()
    if suffix not in SPLAT_FORMATS:
        raise InputError(path, f"splats are read and written as {' or '.join(SPLAT_FORMATS)}, not {suffix or 'no suffix'!r}")
    return SPLAT_FORMATS[suffix]


def read_splats(path: str | Path) -> Splats:
    return _format(Path(path))[0](path)


def write_splats(splats: Splats, path: str | Path) -> Path:
    return _format(Path(path))[1](splats, path)


def unpremultiplied(image: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """An alpha-mode render's (H, W, C) colours over a zero background divided by its (H, W)
    coverage: the splats' own colour where they cover a pixel (left as it is where nothing does)."""
    return np.asarray(image, dtype=np.float64) / np.where(coverage > 0, coverage, 1)[..., None]


def render_rgba(image: np.ndarray, coverage: np.ndarray, mode: str = "alpha") -> np.ndarray:
    """A render's (H, W, 3) colours (alpha mode over a zero background: premultiplied by coverage;
    normalised mode: NaN where no splat reached) and (H, W) coverage 0–1 → (H, W, 4) uint8 RGBA,
    straight colour, alpha the coverage in alpha mode and 1 wherever a splat reached in the
    normalised mode, 0 where nothing was drawn."""
    image = np.asarray(image, dtype=np.float64)
    coverage = np.clip(np.nan_to_num(np.asarray(coverage, dtype=np.float64)), 0, 1)
    known = np.isfinite(image).all(axis=2) & (coverage > 0)
    colour = np.nan_to_num(image)
    if mode == "alpha":
        colour = unpremultiplied(colour, coverage)
        alpha = np.where(known, coverage, 0)
    else:
        alpha = known.astype(np.float64)
    rgba = np.concatenate([np.where(known[..., None], np.clip(colour, 0, 1), 0), alpha[..., None]], axis=2)
    return np.round(rgba * 255).astype(np.uint8)


def png_bytes(rgba: np.ndarray) -> bytes:
    """An (H, W, 3 or 4) uint8 image as PNG bytes."""
    import io

    from matplotlib import image as mpimg

    buffer = io.BytesIO()
    mpimg.imsave(buffer, rgba, format="png")
    return buffer.getvalue()


def write_png(rgba: np.ndarray, path: str | Path) -> Path:
    """Write an (H, W, 3 or 4) uint8 image as PNG, atomically."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(path, "renders are written as PNG; name the file .png")
    with atomic_path(path) as temporary:
        temporary.write_bytes(png_bytes(rgba))
    return path
