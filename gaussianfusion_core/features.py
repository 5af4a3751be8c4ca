"""Per-point descriptors from KD-tree neighbourhoods, the embeddings that clustering works on.

Geometry, at several neighbourhood sizes (k nearest points): the covariance eigenvalue features
from pgeof — linearity, planarity, scattering, verticality, change of curvature — and what the
eigenvalue ratios give besides (omnivariance, anisotropy, eigenentropy), the local density, the
normal; then height above the local ground (a grid of lowest points, eroded so roofs do not count
as ground) and height relative to the local vertical extent. Spectral and thermal attributes (RGB, NIR and
NDVI, LiDAR intensity, τ) join when the cloud has them.

Every column is standardised (zero mean, unit standard deviation), then each modality group is
scaled by 1/√(its column count), so a group of many columns or a large unit never dominates the
distances. Constant columns carry no information and become 0; missing values (NaN) become 0, the
column's mean. The columns before standardising (``descriptor_columns``) are point-local, given
the flight-level frame they are computed in (``DescriptorFrame``: the mean the coordinates are
taken from, the ground's grid), so a tile with a halo as wide as ``DescriptorParams.ground_reach``
gives its points the whole flight's columns; the standardisation's moments
(``ColumnMoments``) merge over tiles (``tiled_stages``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError

EIGEN_FEATURES = ("linearity", "planarity", "scattering", "verticality", "curvature", "omnivariance",
                  "anisotropy", "eigenentropy")
#: pgeof's feature columns, in its order.
PGEOF_COLUMNS = ("linearity", "planarity", "scattering", "verticality", "normal_x", "normal_y", "normal_z",
                 "length", "surface", "volume", "curvature")
#: The hand-made embeddings this module computes (the encoder registry is gaussianfusion_core.encoders).
DESCRIPTORS = ("raw", "geometric")
GEOMETRIC_SHAPE = ("linearity", "planarity", "scattering", "verticality")


@dataclass(frozen=True)
class DescriptorParams:
    """``scales``: neighbourhood sizes (k nearest points, the point included); ``ground_cell`` (CRS
    units): grid of the local ground; ``ground_window``: erosion window of that grid, wider than the
    largest building (CRS units); ``height_cap``: the geometric embedding's height above ground
    saturates there (CRS units)."""

    scales: tuple[int, ...] = (10, 30, 60)
    ground_cell: float = 1.0
    ground_window: float = 30.0
    height_cap: float = 3.0

    def __post_init__(self):
        if not self.scales or min(self.scales) < 3:
            raise InputError(None, f"descriptor scales need at least 3 neighbours each, got {self.scales}")

    @property
    def ground_window_cells(self) -> int:
        return max(1, int(round(self.ground_window / self.ground_cell)))

    @property
    def ground_reach(self) -> float:
        """How far from a point the ground under it is looked for (CRS units): the lowest points
        of the cells within one window (erosion, then smoothing, each half a window), plus the
        point's own cell."""
        return (self.ground_window_cells + 1) * self.ground_cell


@dataclass(frozen=True)
class DescriptorFrame:
    """Where a cloud's descriptors are computed from, flight-wide: ``centre`` (3,) the coordinates
    are taken relative to before they become float32 (the mean of the flight's points),
    ``ground_corner`` (2,) the lower-left corner of ground cell (0, 0), ``ground_cells`` (2,) the
    flight's cells along x and y, ``ground_floor`` the height of a cell with no point within reach
    (the flight's lowest z); all in the cloud's frame, CRS units."""

    centre: tuple[float, float, float]
    ground_corner: tuple[float, float]
    ground_cells: tuple[int, int]
    ground_floor: float

    @classmethod
    def of_flight(cls, low, high, mean, params: "DescriptorParams") -> "DescriptorFrame":
        """The frame of a flight whose points lie between ``low`` and ``high`` (3,) — exactly its
        minimum and maximum — with ``mean`` (3,)."""
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        cells = np.floor((high[:2] - low[:2]) / params.ground_cell).astype(np.int64) + 1
        return cls(tuple(float(v) for v in mean), (float(low[0]), float(low[1])), (int(cells[0]), int(cells[1])),
                   float(low[2]))

    @classmethod
    def of(cls, cloud: PointCloud, params: "DescriptorParams") -> "DescriptorFrame":
        return cls.of_flight(cloud.xyz.min(axis=0), cloud.xyz.max(axis=0), cloud.xyz.mean(axis=0), params)


@dataclass(frozen=True)
class Embedding:
    """``values`` (N, F) float32, standardised; ``names`` (F,) and ``groups`` (F,) per column."""

    values: np.ndarray
    names: tuple[str, ...]
    groups: tuple[str, ...]


def embed(cloud: PointCloud, encoder: str, params: DescriptorParams = DescriptorParams()) -> Embedding:
    """The per-point embedding of ``encoder``, standardised per modality group.

    ``raw`` (the baseline): x, y, z and the attributes as they are — RGB, NIR, LiDAR intensity
    (log), τ. ``geometric``: log(1 + height above ground) as one group; linearity, planarity,
    scattering and verticality at every scale as another (the other eigen features are near
    copies of these: anisotropy = 1 − scattering, omnivariance, eigenentropy and curvature grow with
    scattering; density follows the scan pattern more than the structure); NDVI and τ when present.
    """
    return standardised(descriptor_columns(cloud, encoder, params).columns)


class DescriptorColumns(NamedTuple):
    """``columns``: (group, name) → (N,) ``embed``'s columns before standardising; ``reach``: (N,)
    float32 each point's distance to the farthest neighbour its descriptors use (CRS units; None
    for ``raw``, which has no neighbourhoods)."""

    columns: dict[tuple[str, str], np.ndarray]
    reach: np.ndarray | None


def descriptor_columns(cloud: PointCloud, encoder: str, params: DescriptorParams = DescriptorParams(),
                       frame: DescriptorFrame | None = None) -> DescriptorColumns:
    """``embed``'s columns before standardising, in ``frame`` (default: the cloud's own,
    ``DescriptorFrame.of``)."""
    if encoder not in DESCRIPTORS:
        raise InputError(None, f"unknown encoder {encoder!r} (use {', '.join(DESCRIPTORS)})")
    if len(cloud) < 2:
        raise InputError(None, f"a cloud of {len(cloud)} point(s) has no neighbourhoods to describe")
    if encoder == "raw":
        columns = {("position", axis): cloud.xyz[:, index] for index, axis in enumerate("xyz")}
        columns.update({key: value for key, value in _attribute_columns(cloud).items() if key[1] != "ndvi"})
        return DescriptorColumns(columns, None)
    descriptors = geometric_descriptors(cloud, params, frame)
    height = descriptors["geometry", "height_above_ground"]
    columns = {("height", "height_above_ground_capped"): np.clip(height, 0, params.height_cap)}
    columns.update({("shape", name): values for (_, name), values in descriptors.items()
                    if name.rsplit("_k", 1)[0] in GEOMETRIC_SHAPE})
    columns.update({key: value for key, value in _attribute_columns(cloud).items()
                    if key[1] in ("ndvi", "tau")})
    return DescriptorColumns(columns, descriptors["geometry", "neighbour_reach"])


def geometric_descriptors(cloud: PointCloud, params: DescriptorParams = DescriptorParams(),
                          frame: DescriptorFrame | None = None) -> dict:
    """(group, name) → (N,) float32 geometry columns: per scale k the eigen features, log density;
    normal (middle scale); height above ground; relative height; the distance to the k-th
    neighbour of the largest scale (``neighbour_reach``) — in ``frame`` (default: the cloud's own)."""
    import pgeof

    frame = DescriptorFrame.of(cloud, params) if frame is None else frame
    xyz = (cloud.xyz - np.asarray(frame.centre)).astype(np.float32)
    scales = sorted({min(k, len(cloud)) for k in params.scales})
    largest = scales[-1]
    neighbours, squared_distances = _knn(xyz, largest)
    columns: dict[tuple[str, str], np.ndarray] = {}
    offsets = np.arange(0, len(xyz) * largest + 1, largest, dtype=np.uint32)
    features = pgeof.compute_features_multiscale(xyz, neighbours.ravel(), offsets, scales)  # (N, S, 11)
    for scale_index, k in enumerate(scales):
        named = dict(zip(PGEOF_COLUMNS, features[:, scale_index].T))
        for name, values in _eigen_features(named).items():
            columns["geometry", f"{name}_k{k}"] = values
        radius = np.maximum(np.sqrt(squared_distances[:, k - 1]), 1e-6)
        columns["geometry", f"log_density_k{k}"] = np.log(k / (4 / 3 * np.pi * radius ** 3)).astype(np.float32)
    columns["geometry", "neighbour_reach"] = np.sqrt(squared_distances[:, largest - 1])
    middle = dict(zip(PGEOF_COLUMNS, features[:, len(scales) // 2].T))
    for axis in "xyz":
        columns["geometry", f"normal_{axis}"] = np.abs(middle[f"normal_{axis}"]) if axis != "z" \
            else middle["normal_z"]
    above, relative = local_heights(cloud, params, frame)
    columns["geometry", "height_above_ground"] = above.astype(np.float32)
    columns["geometry", "relative_height"] = relative.astype(np.float32)
    return columns


def height_above_ground(cloud: PointCloud, params: DescriptorParams = DescriptorParams()) -> np.ndarray:
    """(N,) height of each point above the local ground (CRS units); see ``local_heights``."""
    return local_heights(cloud, params)[0]


GAUSSIAN_K, GAUSSIAN_BLOCK = 20, 100_000


class LocalGaussians(NamedTuple):
    """Each point's k-neighbourhood as a Gaussian: ``offset`` (N, 3) its mean minus the point,
    ``eigenvalues`` (N, 3) of its covariance, ascending (CRS units²), ``eigenvectors`` (N, 3, 3)
    the matching unit columns, ``opacity`` (N,) the local density over its reference (the 95th
    percentile over the points), clipped to 1 (the method's splat opacity), ``density`` (N,) the
    local density k / (4/3 π r_k³) and ``reach`` (N,) r_k, the distance to the k-th nearest (CRS units)."""

    offset: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    opacity: np.ndarray
    density: np.ndarray
    reach: np.ndarray


def local_gaussians(xyz: np.ndarray, k: int = GAUSSIAN_K, at: np.ndarray | None = None,
                    centre: np.ndarray | None = None, density_reference: float | None = None) -> LocalGaussians:
    """``LocalGaussians`` of the points ``at`` (indices; default all) of ``xyz`` (N, 3), the point
    itself among its k nearest of ``xyz`` (a multi-threaded KD-tree on float32 coordinates about
    ``centre``, default their mean; covariances in blocks of ``GAUSSIAN_BLOCK`` points, float64).
    ``density_reference``: the density of opacity 1 (default the 95th percentile of theirs)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    k = min(k, len(xyz))
    at = np.arange(len(xyz)) if at is None else np.asarray(at)
    neighbours, reach = _nearest(xyz, k, at, centre)
    offset = np.empty((len(at), 3))
    eigenvalues, eigenvectors = np.empty((len(at), 3)), np.empty((len(at), 3, 3))
    for start in range(0, len(at), GAUSSIAN_BLOCK):
        block = slice(start, start + GAUSSIAN_BLOCK)
        points = xyz[neighbours[block]]  # (n, k, 3)
        mean = points.mean(axis=1)
        centred = points - mean[:, None]
        eigenvalues[block], eigenvectors[block] = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)
        offset[block] = mean - xyz[at[block]]
    density = _density(reach, k)
    reference = np.percentile(density, 95) if density_reference is None else density_reference
    return LocalGaussians(offset, np.maximum(eigenvalues, 0.0), eigenvectors, np.clip(density / reference, 0, 1),
                          density, reach)


def local_densities(xyz: np.ndarray, k: int = GAUSSIAN_K, at: np.ndarray | None = None,
                    centre: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``local_gaussians``' ``density`` and ``reach`` (N,) of the points ``at`` alone, without
    their covariances (the same search, so the same values)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    k = min(k, len(xyz))
    _, reach = _nearest(xyz, k, np.arange(len(xyz)) if at is None else np.asarray(at), centre)
    return _density(reach, k), reach


def _nearest(xyz: np.ndarray, k: int, at: np.ndarray, centre: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest of each point ``at`` (indices into ``xyz``, the point itself first) and the
    distance to the k-th (float64), searched on float32 coordinates about ``centre`` (default the mean)."""
    frame = (xyz - (xyz.mean(axis=0) if centre is None else np.asarray(centre))).astype(np.float32)
    neighbours, squared = _knn(frame, k, frame[at])
    return neighbours, np.sqrt(squared[:, -1]).astype(np.float64)


def _density(reach: np.ndarray, k: int) -> np.ndarray:
    """k / (4/3 π r_k³): the density of a k-neighbourhood of radius ``reach`` (points per CRS unit³)."""
    return k / (4 / 3 * np.pi * np.maximum(reach, 1e-6) ** 3)


def gaussian_descriptor(cloud: PointCloud, k: int = GAUSSIAN_K) -> dict[str, np.ndarray]:
    """The Gaussian descriptor ``[μ; eig(Σ); α; r, g, b; τ; n]`` of each point's k-neighbourhood
    (``local_gaussians``): μ (3) the neighbourhood mean minus the point, eig(Σ) (3) the covariance
    eigenvalues largest first (CRS units²), α the density opacity, r, g, b and τ when the cloud has
    them, n (3) the normal (smallest eigenvector, +Z). Name → (N,) float32."""
    local = local_gaussians(cloud.xyz, k)
    normal = local.eigenvectors[:, :, 0] * np.where(local.eigenvectors[:, 2:3, 0] < 0, -1, 1)
    columns = {}
    for axis, name in enumerate("xyz"):
        columns[f"mu_{name}"] = local.offset[:, axis].astype(np.float32)
    for rank in range(3):
        columns[f"eig_{rank + 1}"] = local.eigenvalues[:, 2 - rank].astype(np.float32)
    for axis, name in enumerate("xyz"):
        columns[f"normal_{name}"] = normal[:, axis].astype(np.float32)
    columns["alpha"] = local.opacity.astype(np.float32)
    for name in ("red", "green", "blue", "tau"):
        if name in cloud.attrs:
            columns[name] = np.asarray(cloud.attrs[name], dtype=np.float32)
    return columns


def local_heights(cloud: PointCloud, params: DescriptorParams = DescriptorParams(),
                  frame: DescriptorFrame | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N,) height above the local ground, and (N,) relative height 0–1 between that ground and the
    local top. Ground: the lowest point of each ``ground_cell`` grid cell, eroded by a minimum filter
    over ``ground_window`` so that roofs and canopy do not count as ground, then smoothed over the
    same window; top: the highest point within the window. The grid is ``frame``'s (default: the
    cloud's own), worked on over the cells the cloud's points span grown by
    ``params.ground_reach`` (clipped to the flight's), so a tile with such a halo gives its own
    points the whole flight's heights."""
    from scipy import ndimage

    frame = DescriptorFrame.of(cloud, params) if frame is None else frame
    xy, z = cloud.xyz[:, :2], cloud.xyz[:, 2]
    cells = np.floor((xy - np.asarray(frame.ground_corner)) / params.ground_cell).astype(np.int64)
    reach = params.ground_window_cells + 1
    first = np.maximum(cells.min(axis=0) - reach, 0)
    last = np.minimum(cells.max(axis=0) + reach, np.asarray(frame.ground_cells) - 1)
    cells -= first
    shape = tuple(last - first + 1)
    index = (cells[:, 0], cells[:, 1])
    lowest, highest = np.full(shape, np.inf), np.full(shape, -np.inf)
    np.minimum.at(lowest, index, z)
    np.maximum.at(highest, index, z)
    window = params.ground_window_cells
    ground = ndimage.minimum_filter(lowest, size=window, mode="nearest")
    ground[~np.isfinite(ground)] = frame.ground_floor
    ground = ndimage.uniform_filter(ground, size=window, mode="nearest")
    top = ndimage.maximum_filter(highest, size=window, mode="nearest")
    above = z - ground[index]
    extent = top[index] - ground[index]
    relative = np.clip(np.where(extent > 0, above / np.where(extent > 0, extent, 1.0), 0.0), 0, 1)
    return above, relative


@dataclass(frozen=True)
class ColumnMoments:
    """Per column (F,) float64: how many finite values, their mean and their sum of squared
    deviations from it; merged over parts of a cloud (Chan et al.'s pairwise update) they are the
    whole's, up to rounding."""

    count: np.ndarray
    mean: np.ndarray
    squares: np.ndarray

    @classmethod
    def of(cls, columns: dict) -> "ColumnMoments":
        count, mean, squares = [], [], []
        for data in columns.values():
            data = np.asarray(data, dtype=np.float64)
            finite = data[np.isfinite(data)]
            count.append(len(finite))
            mean.append(finite.mean() if len(finite) else 0.0)
            squares.append(np.sum((finite - mean[-1]) ** 2) if len(finite) else 0.0)
        return cls(np.array(count, dtype=np.float64), np.array(mean), np.array(squares))

    def merged(self, other: "ColumnMoments") -> "ColumnMoments":
        count = self.count + other.count
        share = np.divide(other.count, count, out=np.zeros_like(count), where=count > 0)
        delta = other.mean - self.mean
        return ColumnMoments(count, self.mean + delta * share, self.squares + other.squares + delta ** 2 * self.count * share)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.divide(self.squares, self.count, out=np.zeros_like(self.squares), where=self.count > 0))


def standardised(columns: dict[tuple[str, str], np.ndarray], moments: ColumnMoments | None = None) -> Embedding:
    """Z-scores per column with ``moments`` (default: the columns' own), each modality group scaled
    to unit total weight (see module)."""
    keys = list(columns)
    groups = [group for group, _ in keys]
    moments = ColumnMoments.of(columns) if moments is None else moments
    spreads = moments.std
    values = np.empty((len(next(iter(columns.values()))), len(keys)), dtype=np.float32)
    for column, key in enumerate(keys):
        data = np.asarray(columns[key], dtype=np.float64)
        centre, spread = moments.mean[column], spreads[column]
        scaled = (data - centre) / spread if spread > 0 else np.zeros_like(data)
        values[:, column] = np.nan_to_num(scaled, nan=0.0, posinf=0.0, neginf=0.0) / np.sqrt(groups.count(key[0]))
    return Embedding(values, tuple(name for _, name in keys), tuple(groups))


def _attribute_columns(cloud: PointCloud) -> dict:
    """Spectral (RGB, NIR, NDVI), LiDAR intensity and thermal (τ) columns the cloud carries."""
    attrs, columns = cloud.attrs, {}
    for name in ("red", "green", "blue", "nir"):
        if name in attrs:
            columns["spectral", name] = attrs[name]
    if "red" in attrs and "nir" in attrs:
        red, nir = np.asarray(attrs["red"], np.float64), np.asarray(attrs["nir"], np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            columns["spectral", "ndvi"] = np.where(nir + red > 0, (nir - red) / (nir + red), 0.0)
    if "intensity" in attrs:
        columns["intensity", "log_intensity"] = np.log1p(np.asarray(attrs["intensity"], np.float64))
    if "tau" in attrs:
        columns["thermal", "tau"] = attrs["tau"]
    return columns


def _eigen_features(pgeof_columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The eigen features of one scale: pgeof's, and those its ratios give. With λ₁ ≥ λ₂ ≥ λ₃,
    linearity = (λ₁ − λ₂)/λ₁ and scattering = λ₃/λ₁ give the relative eigenvalues (1, 1 − lin, scat)."""
    linearity, scattering = pgeof_columns["linearity"], pgeof_columns["scattering"]
    relative = np.stack([np.ones_like(linearity), 1 - linearity, scattering], axis=1).astype(np.float64)
    share = relative / relative.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -np.sum(np.where(share > 0, share * np.log(share), 0.0), axis=1)
    return {
        "linearity": linearity, "planarity": pgeof_columns["planarity"], "scattering": scattering,
        "verticality": pgeof_columns["verticality"], "curvature": pgeof_columns["curvature"],
        "omnivariance": np.cbrt(np.prod(share, axis=1)).astype(np.float32),
        "anisotropy": (1 - scattering).astype(np.float32),
        "eigenentropy": entropy.astype(np.float32),
    }


def _knn(xyz: np.ndarray, k: int, query: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(Q, k) uint32 indices into ``xyz`` of each of ``query``'s points' (default ``xyz`` itself;
    a point of ``xyz`` first) k nearest and float32 squared distances, nearest first, from pgeof's
    multi-threaded KD-tree (nanoflann; 2.4× faster than scipy's on 1M points at k = 60)."""
    import pgeof

    return pgeof.knn_search(xyz, xyz if query is None else query, k)
