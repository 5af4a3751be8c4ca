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
    ``confidence`` (N,) float32 in 0–1 (0: unassigned; see each method for its meaning) and, from
    ``interpolate``, ``reach`` (N,): each target's distance to the farthest of the source points it
    drew on (its k-th nearest; inf with fewer than k; CRS units)."""

    values: dict[str, np.ndarray]
    confidence: np.ndarray
    reach: np.ndarray | None = None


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
    must_overlap: bool = True,
) -> RasterSample:
    """Sample the raster's bands at the cloud's points. A window of the file gives the whole
    file's values at every point whose pixels it holds (``raster_window``'s, around the points).

    ``band_names`` names each band in order; an empty name skips that band. Pixel values are
    scaled to 0–1 by the type's full scale (255 for 8-bit). A pixel is no-data when every band
    equals the raster's no-data value (GDAL's dataset mask). When both CRSs are known and differ,
    the points' positions are reprojected into the raster's CRS for sampling (the cloud is not
    moved). Raises ``InputError`` when no point falls on valid pixels (``must_overlap``; else
    every point is unknown).
    """
    if method not in SAMPLING_METHODS:
        raise InputError(raster.path, f"unknown sampling method {method!r} (use {SAMPLING_METHODS})")
    if len(band_names) != raster.band_count:
        raise InputError(raster.path, f"{len(band_names)} band names given for {raster.band_count} bands")
    columns, rows = _pixel_coordinates(cloud, raster)
    height, width = raster.shape
    inside = (columns >= 0) & (columns <= width) & (rows >= 0) & (rows <= height)

    if method == "nearest":
        col = np.clip(np.floor(columns), 0, width - 1).astype(np.intp)
        row = np.clip(np.floor(rows), 0, height - 1).astype(np.intp)
        taps = [(row, col, np.ones(len(col)))]
    else:
        taps = _bilinear_taps(columns - 0.5, rows - 0.5, width, height)
    # taps in the file's pixels (the same arithmetic for a window as for the whole), read from the
    # window's data: a tap the window does not hold counts as invalid
    valid_pixel = raster.valid
    window_taps = [_in_window(row, col, raster.offset, valid_pixel.shape) for row, col, _ in taps]
    weights = [weight * inside * held * valid_pixel[row, col] if valid_pixel.size else np.zeros(len(cloud))
               for (_, _, weight), (row, col, held) in zip(taps, window_taps)]
    confidence = np.sum(weights, axis=0)
    known = confidence > 1e-9
    if not known.any() and not must_overlap:
        return RasterSample({name: np.full(len(cloud), np.nan, dtype=np.float32) for name in band_names if name},
                            np.zeros(len(cloud), dtype=np.float32))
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
        total = np.sum([weight * pixels[row, col] for (row, col, _), weight in zip(window_taps, weights)], axis=0)
        sampled = np.full(len(cloud), np.nan, dtype=np.float32)
        sampled[known] = total[known] / confidence[known] / scale
        values[name] = sampled
    return RasterSample(values, np.where(known, confidence, 0.0).astype(np.float32))


def raster_window(cloud: PointCloud, raster: Raster, margin: int = 2) -> tuple[tuple[int, int], tuple[int, int]]:
    """The pixels ((row start, stop), (col start, stop)) of the file of ``raster`` (its
    georeferencing: a window of no pixels will do) that sampling the cloud's points reads, with
    ``margin`` pixels more on each side; ``read_raster`` clips it to the file."""
    columns, rows = _pixel_coordinates(cloud, raster)
    finite = np.isfinite(columns) & np.isfinite(rows)
    if not finite.any():
        return (0, 0), (0, 0)
    return ((int(np.floor(rows[finite].min())) - margin, int(np.ceil(rows[finite].max())) + margin),
            (int(np.floor(columns[finite].min())) - margin, int(np.ceil(columns[finite].max())) + margin))


def _pixel_coordinates(cloud: PointCloud, raster: Raster) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (column, row) pixel coordinates (N,) of each point in the raster's file,
    corner convention."""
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


def _in_window(row: np.ndarray, col: np.ndarray, offset: tuple[int, int], shape: tuple[int, int]):
    """File pixel (row, col) (N,) as indices into a window's data starting at ``offset`` of
    ``shape`` (clipped), and (N,) bool: whether the window holds the pixel."""
    row, col = row - offset[0], col - offset[1]
    held = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
    return np.clip(row, 0, max(shape[0] - 1, 0)), np.clip(col, 0, max(shape[1] - 1, 0)), held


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


# --- Point-to-point interpolation -----------------------------------------------------------

INTERPOLATION_METHODS = ("nearest", "gaussian", "bilateral")
TARGET_BLOCK = 250_000
FALLBACK_CONFIDENCE = 0.5


@dataclass(frozen=True)
class InterpolationParams:
    """Gaussian-weighted kNN interpolation settings.

    ``k`` neighbours; σ per target point = ``sigma_factor`` (0.4–1.0; default 0.5, the best of
    0.4–0.7 on a validation split of both held-out benchmarks, ``benchmarks/accuracy.py``) × the
    median of its k neighbour distances; neighbours beyond ``truncation`` × σ contribute nothing. When the kept
    weights sum below ``min_weight`` the point falls back to its nearest neighbour (``fallback =
    "nearest"``, confidence 0.5) or stays unassigned (``"unassigned"``: NaN, confidence 0).
    ``max_distance`` (CRS units, None = no limit): points whose nearest source is farther are
    unassigned. Bilateral weights multiply by a range kernel exp(−‖a_j − a_ref‖² / σ_a²): with a
    ``guide`` (``"z"`` or an attribute both clouds carry, e.g. LiDAR intensity) a_j is the
    neighbour's guide value and a_ref the target point's own (a joint bilateral filter); without
    one, a is the transferred attributes and a_ref the nearest source's values. σ_a =
    ``attribute_sigma`` or, when None, 1.4826 × the median |a_j − a_ref| over the neighbourhoods.
    ``metric = "mahalanobis"`` measures neighbour distances with the inverse covariance of the k
    neighbours (Σ + ``regularisation`` × trace(Σ)/3 · I, scaled to unit mean eigenvalue), so an
    anisotropic neighbourhood — a wire, a kerb, a façade — weighs along its extent.
    """

    k: int = 8
    sigma_factor: float = 0.5
    truncation: float = 3.0
    min_weight: float = 1e-3
    fallback: str = "nearest"
    max_distance: float | None = None
    attribute_sigma: float | None = None
    guide: str | None = None
    metric: str = "euclidean"
    regularisation: float = 0.1

    def __post_init__(self):
        if self.metric not in ("euclidean", "mahalanobis"):
            raise InputError(None, f"metric must be 'euclidean' or 'mahalanobis', got {self.metric!r}")
        if self.k < 1:
            raise InputError(None, f"k must be at least 1, got {self.k}")
        if not 0 < self.sigma_factor:
            raise InputError(None, f"sigma_factor must be positive, got {self.sigma_factor}")
        if self.fallback not in ("nearest", "unassigned"):
            raise InputError(None, f"fallback must be 'nearest' or 'unassigned', got {self.fallback!r}")


def interpolate(
    source: PointCloud, target: PointCloud, names: Sequence[str], method: str = "gaussian",
    params: InterpolationParams = InterpolationParams(),
) -> PointTransfer:
    """Move the named attributes of ``source`` onto ``target`` points.

    ``nearest``: the nearest source point's values. ``gaussian``: adaptive Gaussian-weighted kNN.
    ``bilateral``: Gaussian × attribute similarity, so values do not bleed across edges. Targets
    are processed in blocks (memory linear in points); KD-tree queries use every core.
    """
    from scipy.spatial import cKDTree

    from gaussianfusion_core.cloud import in_common_crs

    if method not in INTERPOLATION_METHODS:
        raise InputError(None, f"unknown transfer method {method!r} (use {', '.join(INTERPOLATION_METHODS)})")
    missing = [name for name in names if name not in source.attrs]
    if missing:
        raise InputError(None, f"the source cloud has no attribute {', '.join(missing)}")
    source = in_common_crs(target, source)
    valid = np.all([np.isfinite(np.asarray(source.attrs[name], dtype=np.float64)) for name in names], axis=0)
    source = source.select(valid)
    if len(source) == 0:
        raise InputError(None, "the source cloud has no point with finite values to transfer")
    values = np.column_stack([np.asarray(source.attrs[name], dtype=np.float64) for name in names])
    source_xyz = source.xyz_relative_to(target.origin)
    guide = params.guide if method == "bilateral" else None
    if guide is not None:
        guide_source, guide_target = _guide_values(source_xyz, source, guide), _guide_values(target.xyz, target, guide)
    tree = cKDTree(source_xyz)
    k = 1 if method == "nearest" else min(params.k, len(source))
    out = np.full((len(target), len(names)), np.nan)
    confidence = np.zeros(len(target), dtype=np.float32)
    reach = np.empty(len(target))
    attribute_sigma = params.attribute_sigma
    for start in range(0, len(target), TARGET_BLOCK):  # blocks of target points
        block = slice(start, start + TARGET_BLOCK)
        distances, index = tree.query(target.xyz[block], k=k, workers=-1)
        distances, index = distances.reshape(len(distances), k), index.reshape(len(index), k)
        reach[block] = distances[:, -1]
        near = values[index]  # (n, k, c)
        result = near[:, 0].copy()
        weight_total = np.ones(len(result))
        if method != "nearest":
            if params.metric == "mahalanobis":
                distances = _mahalanobis_distances(target.xyz[block], source_xyz[index], params.regularisation)
            sigma = params.sigma_factor * np.median(distances, axis=1, keepdims=True)
            sigma = np.where(sigma > 0, sigma, np.finfo(float).tiny)
            weights = np.exp(-(distances / sigma) ** 2) * (distances <= params.truncation * sigma)
            if method == "bilateral":
                if guide is None:
                    neighbour_range, reference_range = near, near[:, :1]
                else:
                    neighbour_range = guide_source[index][:, :, None]
                    reference_range = guide_target[block][:, None, None]
                difference = np.sum((neighbour_range - reference_range) ** 2, axis=2)
                if attribute_sigma is None:
                    attribute_sigma = _robust_attribute_sigma(difference)
                weights = weights * np.exp(-difference / attribute_sigma**2)
            weight_total = weights.sum(axis=1)
            weighted = np.einsum("nk,nkc->nc", weights, near) / np.maximum(weight_total, 1e-300)[:, None]
            enough = weight_total >= params.min_weight
            result = np.where(enough[:, None], weighted, result if params.fallback == "nearest" else np.nan)
        block_confidence = np.ones(len(result), dtype=np.float32)
        if method != "nearest":
            block_confidence[weight_total < params.min_weight] = (
                FALLBACK_CONFIDENCE if params.fallback == "nearest" else 0.0)
        if params.max_distance is not None:
            too_far = distances[:, 0] > params.max_distance
            result[too_far] = np.nan
            block_confidence[too_far] = 0
        out[block], confidence[block] = result, block_confidence
    dtype = {name: np.result_type(source.attrs[name].dtype, np.float32) for name in names}
    return PointTransfer({name: out[:, i].astype(dtype[name]) for i, name in enumerate(names)}, confidence,
                         reach if k == params.k or method == "nearest" else np.full(len(target), np.inf))


def _mahalanobis_distances(points: np.ndarray, neighbours: np.ndarray, regularisation: float) -> np.ndarray:
    """Distances (n, k) from each point (n, 3) to its neighbours (n, k, 3) in the metric of the
    neighbours' covariance, normalised to unit mean eigenvalue so lengths stay in CRS units."""
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", centred, centred) / neighbours.shape[1]
    scale = np.trace(covariance, axis1=1, axis2=2)[:, None, None] / 3
    scale = np.where(scale > 0, scale, 1.0)
    covariance = covariance / scale + regularisation * np.eye(3)
    offsets = neighbours - points[:, None, :]
    solved = np.linalg.solve(covariance[:, None], offsets[..., None])[..., 0]
    return np.sqrt(np.maximum(np.einsum("nki,nki->nk", offsets, solved), 0))


def _guide_values(xyz: np.ndarray, cloud: PointCloud, guide: str) -> np.ndarray:
    if guide == "z":
        return xyz[:, 2]
    if guide not in cloud.attrs:
        raise InputError(None, f"bilateral guide {guide!r} is not an attribute of both clouds")
    return np.asarray(cloud.attrs[guide], dtype=np.float64)


def _robust_attribute_sigma(squared_difference: np.ndarray) -> float:
    """1.4826 × the median |a_j − a_ref| over a block's neighbours other than the nearest."""
    spread = np.sqrt(squared_difference[:, 1:])
    sigma = 1.4826 * float(np.median(spread)) if spread.size else 0.0
    return sigma if sigma > 0 else 1.0


# --- Projection of images onto points, with visibility --------------------------------------

@dataclass(frozen=True)
class PosedImage:
    """A pinhole frame (COLMAP SIMPLE_RADIAL): ``values`` (H, W) or (H, W, C); ``rotation``
    (3, 3) and ``translation`` (3,) map absolute CRS coordinates into the camera frame
    (x_cam = R x + t, +Z forward); ``focal`` px, ``principal`` (cx, cy) px, radial ``k1``."""

    values: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    focal: float
    principal: tuple[float, float]
    k1: float = 0.0


def zbuffer_visible(rows: np.ndarray, columns: np.ndarray, depth: np.ndarray,
                    tolerance: np.ndarray | float, reach: int = 1) -> np.ndarray:
    """Mask of points whose depth is within ``tolerance`` of the nearest depth around their cell.

    ``rows``/``columns`` (N,) integer z-buffer cells (−1: not projected), ``depth`` (N,) distance
    from the camera. The buffer keeps the nearest depth per cell, then the minimum over the
    (2·reach + 1)² cells around each, so a point just across a cell border from its occluder
    is hidden too (sparse points have no surface between them). Memory: one value per cell.
    """
    from scipy.ndimage import minimum_filter

    visible = np.zeros(len(depth), dtype=bool)
    valid = (rows >= 0) & (columns >= 0)
    if not valid.any():
        return visible
    shape = (int(rows[valid].max()) + 1, int(columns[valid].max()) + 1)
    nearest = np.full(shape, np.inf)
    np.minimum.at(nearest, (rows[valid], columns[valid]), depth[valid])
    around = minimum_filter(nearest, size=2 * reach + 1, mode="constant", cval=np.inf)
    tolerance = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), depth.shape)
    visible[valid] = depth[valid] <= around[rows[valid], columns[valid]] + tolerance[valid]
    return visible


def project_posed_images(
    cloud: PointCloud, images: Sequence[PosedImage], names: Sequence[str],
    normals: np.ndarray | None = None, cell_px: int = 2, depth_tolerance: float = 0.02,
) -> PointTransfer:
    """Each point takes the values of the frame that sees it best: visible in the frame's z-buffer
    (cells of ``cell_px`` pixels; a point farther than the nearest one around its cell by more
    than ``depth_tolerance`` × depth is hidden) and, among those frames, the one with the smallest
    incidence angle (|n·v| largest; with no ``normals``, the most central view). Values are
    sampled bilinearly; ``confidence`` is the chosen view's cos(incidence), 0 when no frame sees
    the point. A loop over frames, vectorised over points."""
    best_score = np.zeros(len(cloud))
    chosen = np.full((len(cloud), len(names)), np.nan)
    for image in images:
        shift = image.rotation @ cloud.origin + image.translation
        camera = cloud.xyz @ image.rotation.T + shift
        depth = camera[:, 2]
        height, width = image.values.shape[:2]
        in_front = depth > 1e-6
        x, y = camera[:, 0] / np.where(in_front, depth, 1), camera[:, 1] / np.where(in_front, depth, 1)
        radial = 1 + image.k1 * (x * x + y * y)
        u = image.focal * x * radial + image.principal[0]
        v = image.focal * y * radial + image.principal[1]
        inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        cell_rows = np.where(inside, v // cell_px, -1).astype(np.int64)
        cell_columns = np.where(inside, u // cell_px, -1).astype(np.int64)
        visible = zbuffer_visible(cell_rows, cell_columns, np.where(inside, depth, np.inf), depth_tolerance * depth)
        view = -(camera / np.linalg.norm(camera, axis=1, keepdims=True))  # point → camera, camera frame
        if normals is not None:
            score = np.abs(np.einsum("ij,ij->i", normals @ image.rotation.T, view))
        else:
            score = -view[:, 2]  # cos of the angle to the optical axis
        better = visible & (score > best_score)
        if not better.any():
            continue
        values = image.values.reshape(height, width, -1).astype(np.float64)
        sampled = np.column_stack([bilinear_pixels(values[:, :, c], u[better] - 0.5, v[better] - 0.5)
                                   for c in range(values.shape[2])])
        chosen[better] = sampled[:, :len(names)]
        best_score[better] = score[better]
    return PointTransfer({name: chosen[:, i].astype(np.float32) for i, name in enumerate(names)},
                         best_score.astype(np.float32))


def project_orthophoto(
    cloud: PointCloud, raster: Raster, band_names: Sequence[str], cell_px: int = 1, depth_tolerance: float = 0.5,
) -> RasterSample:
    """Raster sampling with visibility: an orthophoto sees each cell from above, so a point more
    than ``depth_tolerance`` (CRS units) below the highest point around its cell (``cell_px`` px)
    is hidden (under a canopy or an overhang): NaN and confidence 0 instead of the occluder's
    colour. Visible points are sampled as ``sample_raster`` does."""
    columns, rows = _pixel_coordinates(cloud, raster)
    height, width = raster.data.shape[1:]
    inside = (columns >= 0) & (columns < width) & (rows >= 0) & (rows < height)
    cell_rows = np.where(inside, rows // cell_px, -1).astype(np.int64)
    cell_columns = np.where(inside, columns // cell_px, -1).astype(np.int64)
    visible = zbuffer_visible(cell_rows, cell_columns, -cloud.xyz[:, 2], depth_tolerance)  # from above: −z
    sample = sample_raster(cloud, raster, band_names)
    values = {name: np.where(visible, values, np.float32(np.nan)) for name, values in sample.values.items()}
    return RasterSample(values, np.where(visible, sample.confidence, 0).astype(np.float32))


def bilinear_pixels(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` (H, W) at pixel-centre coordinates x, y (N,), edges clamped."""
    height, width = image.shape
    x, y = np.clip(x, 0, width - 1), np.clip(y, 0, height - 1)
    x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x1]
            + (1 - fx) * fy * image[y1, x0] + fx * fy * image[y1, x1])
