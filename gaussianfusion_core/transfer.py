"""Attribute transfer onto points. This chapter starts with raster sampling: every band of a
georeferenced orthophoto sampled at each point's planimetric position.

A point outside the raster, or whose surrounding pixels are all no-data, gets NaN values and
confidence 0; it is never dropped and never given zeros that would read as black.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gaussianfusion_core.cloud import PointCloud, same_crs
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.raster import Raster

SAMPLING_METHODS = ("bilinear", "nearest")


@dataclass(frozen=True)
class PointTransfer:
    """Attributes moved onto target points: ``values`` name → (N,) (NaN where unassigned),
    ``confidence`` (N,) float32 1 where a source point lay within the distance, else 0."""

    values: dict[str, np.ndarray]
    confidence: np.ndarray


def transfer_nearest(
    source: PointCloud, target: PointCloud, names: Sequence[str], max_distance: float
) -> PointTransfer:
    """Each target point takes the named attributes of its nearest source point (multi-threaded
    KD-tree) when that point is within ``max_distance`` (CRS units); otherwise NaN, confidence 0."""
    from scipy.spatial import cKDTree

    from gaussianfusion_core.cloud import in_common_crs

    source = in_common_crs(target, source)
    distances, index = cKDTree(source.xyz_relative_to(target.origin)).query(target.xyz, k=1, workers=-1)
    assigned = distances <= max_distance
    values = {}
    for name in names:
        taken = source.attrs[name][index].astype(np.float32)
        values[name] = np.where(assigned, taken, np.float32(np.nan))
    return PointTransfer(values, assigned.astype(np.float32))


@dataclass(frozen=True)
class RasterSample:
    """Sampled bands: ``values`` maps band name → (N,) float32 in 0–1 (NaN where unknown);
    ``confidence`` (N,) float32 is the share of the interpolation weight on valid pixels."""

    values: dict[str, np.ndarray]
    confidence: np.ndarray


def sample_raster(
    cloud: PointCloud,
    raster: Raster,
    band_names: Sequence[str],
    method: str = "bilinear",
) -> RasterSample:
    """Sample the raster's bands at the cloud's points.

    ``band_names`` names each band in order; an empty name skips that band. Pixel values are
    scaled to 0–1 by the type's full scale (255 for 8-bit). A pixel is no-data when every band
    equals the raster's no-data value (GDAL's dataset mask). When both CRSs are known and differ,
    the points' positions are reprojected into the raster's CRS for sampling (the cloud is not
    moved). Raises ``InputError`` when no point falls on valid pixels.
    """
    if method not in SAMPLING_METHODS:
        raise InputError(raster.path, f"unknown sampling method {method!r} (use {SAMPLING_METHODS})")
    if len(band_names) != raster.band_count:
        raise InputError(raster.path, f"{len(band_names)} band names given for {raster.band_count} bands")
    columns, rows = _pixel_coordinates(cloud, raster)
    height, width = raster.data.shape[1:]
    inside = (columns >= 0) & (columns <= width) & (rows >= 0) & (rows <= height)

    valid_pixel = np.ones((height, width), dtype=bool)
    if raster.nodata is not None:
        valid_pixel = ~np.all(raster.data == raster.nodata, axis=0)

    if method == "nearest":
        col = np.clip(np.floor(columns), 0, width - 1).astype(np.intp)
        row = np.clip(np.floor(rows), 0, height - 1).astype(np.intp)
        taps = [(row, col, np.ones(len(col)))]
    else:
        taps = _bilinear_taps(columns - 0.5, rows - 0.5, width, height)
    weights = [weight * inside * valid_pixel[row, col] for row, col, weight in taps]
    confidence = np.sum(weights, axis=0)
    known = confidence > 1e-9
    if not known.any():
        cloud_min, cloud_max = cloud.bounds()
        raise InputError(
            raster.path,
            f"raster does not overlap the cloud (raster x/y bounds {np.round(raster.bounds(), 2).tolist()}, "
            f"cloud x/y bounds {np.round([cloud_min[0], cloud_min[1], cloud_max[0], cloud_max[1]], 2).tolist()})",
        )
    values: dict[str, np.ndarray] = {}
    scale = raster.full_scale
    for band, name in enumerate(band_names):
        if not name:
            continue
        pixels = raster.data[band]
        total = np.sum([weight * pixels[row, col] for (row, col, _), weight in zip(taps, weights)], axis=0)
        sampled = np.full(len(cloud), np.nan, dtype=np.float32)
        sampled[known] = total[known] / confidence[known] / scale
        values[name] = sampled
    return RasterSample(values, np.where(known, confidence, 0.0).astype(np.float32))


def _pixel_coordinates(cloud: PointCloud, raster: Raster) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (column, row) pixel coordinates (N,) of each point, corner convention."""
    a, b, c, d, e, f = raster.transform
    if raster.crs is not None and cloud.crs is not None and not same_crs(cloud.crs, raster.crs):
        from pyproj import Transformer

        transformer = Transformer.from_crs(cloud.crs, raster.crs, always_xy=True)
        x, y = transformer.transform(cloud.xyz[:, 0] + cloud.origin[0], cloud.xyz[:, 1] + cloud.origin[1])
        dx, dy = np.asarray(x) - c, np.asarray(y) - f
    else:
        dx = cloud.xyz[:, 0] + (cloud.origin[0] - c)
        dy = cloud.xyz[:, 1] + (cloud.origin[1] - f)
    determinant = a * e - b * d
    if determinant == 0:
        raise InputError(raster.path, "raster transform is singular")
    columns = (e * dx - b * dy) / determinant
    rows = (-d * dx + a * dy) / determinant
    return columns, rows


def _bilinear_taps(u: np.ndarray, v: np.ndarray, width: int, height: int):
    """The four (row, col, weight) taps of bilinear interpolation at pixel-centre coordinates."""
    u = np.clip(u, 0, width - 1)
    v = np.clip(v, 0, height - 1)
    col0, row0 = np.floor(u).astype(np.intp), np.floor(v).astype(np.intp)
    col1, row1 = np.minimum(col0 + 1, width - 1), np.minimum(row0 + 1, height - 1)
    fu, fv = u - col0, v - row0
    return [
        (row0, col0, (1 - fu) * (1 - fv)),
        (row0, col1, fu * (1 - fv)),
        (row1, col0, (1 - fu) * fv),
        (row1, col1, fu * fv),
    ]
