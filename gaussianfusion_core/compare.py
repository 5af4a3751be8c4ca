"""Cloud-to-cloud geometry: how far apart two clouds are, in the first cloud's CRS units.

Every metric rests on nearest-neighbour distances found with a multi-threaded KD-tree, computed
on coordinates relative to the first cloud's origin so projected coordinates keep millimetres.
Directed metrics (RMSE, percentiles) run from cloud 1 to cloud 2; symmetric ones use both ways:

- RMSE: sqrt(mean(d₁₂²)), d₁₂ the distance of each cloud-1 point to its nearest cloud-2 point;
- Chamfer: mean(d₁₂) + mean(d₂₁), the method's Eq. 4.20 (the sum of the mean nearest-neighbour
  distances both ways, not their average);
- Hausdorff: max(max(d₁₂), max(d₂₁));
- F-score at threshold t: precision = share of d₁₂ ≤ t, recall = share of d₂₁ ≤ t, F = 2PR/(P+R).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from gaussianfusion_core.cloud import PointCloud, in_common_crs
from gaussianfusion_core.errors import InputError

PERCENTILES = (50, 90, 95, 99)
DEFAULT_FSCORE_THRESHOLD = 0.05
BATCH_COLUMNS = ["cloud 1", "cloud 2", "RMSE", "Chamfer", "Hausdorff", "points"]


@dataclass(frozen=True)
class CloudComparison:
    """One row of metrics between two clouds (distances in CRS units, shares in 0–1)."""

    rmse: float
    chamfer: float
    hausdorff: float
    p50: float
    p90: float
    p95: float
    p99: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    points_1: int
    points_2: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


class IndexedCloud:
    """A cloud with its KD-tree, built once and queried from any other cloud."""

    def __init__(self, cloud: PointCloud):
        if not len(cloud):
            raise InputError(None, "cannot compare an empty cloud")
        self.cloud = cloud
        self.tree = cKDTree(cloud.xyz, balanced_tree=False, compact_nodes=False)

    def distances_from(self, other: PointCloud) -> np.ndarray:
        """Distance (M,) from each point of ``other`` to its nearest point of this cloud."""
        other = in_common_crs(self.cloud, other)
        distances, _ = self.tree.query(other.xyz_relative_to(self.cloud.origin), k=1, workers=-1)
        return distances


def nearest_distances(source: PointCloud, target: PointCloud) -> np.ndarray:
    """Distance (N,) from each source point to its nearest target point."""
    return IndexedCloud(target).distances_from(source)


def compare_indexed(
    first: IndexedCloud, second: IndexedCloud, threshold: float = DEFAULT_FSCORE_THRESHOLD
) -> CloudComparison:
    """The metric row between two already indexed clouds."""
    if not threshold > 0:
        raise InputError(None, f"the F-score threshold must be positive, got {threshold}")
    forward = second.distances_from(first.cloud)
    backward = first.distances_from(second.cloud)
    precision = float(np.mean(forward <= threshold))
    recall = float(np.mean(backward <= threshold))
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    percentiles = np.percentile(forward, PERCENTILES)
    return CloudComparison(
        rmse=float(np.sqrt(np.mean(forward**2))),
        chamfer=float(forward.mean() + backward.mean()),
        hausdorff=float(max(forward.max(), backward.max())),
        p50=float(percentiles[0]), p90=float(percentiles[1]),
        p95=float(percentiles[2]), p99=float(percentiles[3]),
        precision=precision, recall=recall, fscore=float(fscore), threshold=float(threshold),
        points_1=len(first.cloud), points_2=len(second.cloud),
    )


def compare_clouds(
    cloud_1: PointCloud, cloud_2: PointCloud, threshold: float = DEFAULT_FSCORE_THRESHOLD
) -> CloudComparison:
    """All metrics between two clouds; cloud 2 is reprojected into cloud 1's CRS if they differ."""
    return compare_indexed(IndexedCloud(cloud_1), IndexedCloud(cloud_2), threshold)


def batch_table(
    clouds: Mapping[str, PointCloud],
    pairs: Sequence[tuple[str, str]],
    threshold: float = DEFAULT_FSCORE_THRESHOLD,
) -> pd.DataFrame:
    """The "cloud 1 vs cloud 2" table: one row per named pair, each cloud indexed only once.

    Columns: cloud 1, cloud 2, RMSE, Chamfer, Hausdorff, points (cloud 1's), then points 2,
    the percentiles of d₁₂, precision, recall and F-score.
    """
    indexed: dict[str, IndexedCloud] = {}
    rows = []
    for name_1, name_2 in pairs:
        for name in (name_1, name_2):
            if name not in indexed:
                indexed[name] = IndexedCloud(clouds[name])
        row = compare_indexed(indexed[name_1], indexed[name_2], threshold)
        rows.append({
            "cloud 1": name_1, "cloud 2": name_2, "RMSE": row.rmse, "Chamfer": row.chamfer,
            "Hausdorff": row.hausdorff, "points": row.points_1, "points 2": row.points_2,
            "p50": row.p50, "p90": row.p90, "p95": row.p95, "p99": row.p99,
            "precision": row.precision, "recall": row.recall, "F-score": row.fscore,
            "threshold": row.threshold,
        })
    return pd.DataFrame(rows)


# --- Change distances --------------------------------------------------------------------------

M3C2_FIELDS = ("distance", "uncertainty", "significant", "std_dev1", "std_dev2", "count1", "count2")
#: ``significant`` of a core point whose cylinder holds fewer than 2 points on a side: no distance
#: and no level of detection, so neither significant (1) nor measured and not significant (0).
SIGNIFICANT_UNDEFINED = 255
#: Core points worked at once, at most; fewer where their cylinders hold many points, so that a
#: block's (core, point) pairs stay near ``BLOCK_PAIRS`` (about 100 bytes each while a block is
#: worked: 0.4 GB). The values do not depend on the blocks.
CORE_BLOCK, BLOCK_PAIRS = 20_000, 4_000_000


@dataclass(frozen=True)
class M3C2Params:
    """M3C2 scales in CRS units (Lague et al. 2013, as CloudCompare's plugin implements it).

    ``normal_radius`` (D/2): reference points within it give each core point's normal (PCA,
    oriented to +Z). ``cylinder_radius`` (d/2) and ``cylinder_halflength`` (maximum depth): the
    projection cylinder along that normal. ``registration_error`` is added to the level of
    detection. None picks a scale from the reference's point spacing s: D/2 = 3 s (≈ 30 points on
    a surface), d/2 = 2 s, half-length = 5 × D/2.
    """

    normal_radius: float | None = None
    cylinder_radius: float | None = None
    cylinder_halflength: float | None = None
    registration_error: float = 0.0

    def resolved(self, spacing: float) -> "M3C2Params":
        normal = self.normal_radius or 3.0 * spacing
        return M3C2Params(normal, self.cylinder_radius or 2.0 * spacing,
                          self.cylinder_halflength or 5.0 * normal, self.registration_error)


def default_core_points(reference: PointCloud, params: M3C2Params) -> PointCloud:
    """Core points when none are given: the reference voxel-subsampled at the cylinder radius."""
    from gaussianfusion_core.prep import voxel_downsample

    return voxel_downsample(reference.without_attrs(*reference.attrs), params.cylinder_radius)


def signed_distances(cloud: PointCloud, reference: PointCloud, normals: np.ndarray) -> np.ndarray:
    """Signed cloud-to-cloud distance (N,) of each point of ``cloud`` to its nearest reference
    point, projected on that reference point's normal ((M, 3), unit): positive along the normal."""
    cloud = in_common_crs(reference, cloud)
    xyz = cloud.xyz_relative_to(reference.origin)
    _, index = cKDTree(reference.xyz).query(xyz, k=1, workers=-1)
    return np.einsum("ij,ij->i", xyz - reference.xyz[index], normals[index])


def m3c2(
    reference: PointCloud, compared: PointCloud, core: PointCloud, params: M3C2Params
) -> PointCloud:
    """M3C2 distances of ``compared`` against ``reference`` at the ``core`` points.

    Returns the core points with attributes ``distance`` (mean of compared minus mean of
    reference along the normal), ``uncertainty`` (level of detection at 95 %:
    1.96·(√(σ₁²/n₁ + σ₂²/n₂) + registration error)), ``significant`` (uint8: 1 where |distance| >
    uncertainty, 0 where not), ``std_dev1/2`` (population standard deviations along the normal),
    ``count1/2`` and ``normal_x/y/z``. A core whose cylinder holds fewer than 2 points on a side is
    undefined: distance and uncertainty NaN, ``significant`` = ``SIGNIFICANT_UNDEFINED`` (255).
    Pairs come from KD-tree ball queries in blocks of cores.
    """
    for cloud, what in ((reference, "reference"), (compared, "compared"), (core, "core")):
        if not len(cloud):
            raise InputError(None, f"the {what} cloud is empty")
    compared = in_common_crs(reference, compared)
    core = in_common_crs(reference, core)
    core_xyz = core.xyz_relative_to(reference.origin)
    compared_xyz = compared.xyz_relative_to(reference.origin)
    reference_tree, compared_tree = cKDTree(reference.xyz), cKDTree(compared_xyz)
    normals = np.full((len(core), 3), np.nan)
    stats = {name: np.full(len(core), np.nan) for name in ("mean1", "mean2", "std_dev1", "std_dev2")}
    counts = {name: np.zeros(len(core), dtype=np.int32) for name in ("count1", "count2")}
    reach = float(np.hypot(params.cylinder_radius, params.cylinder_halflength))
    size = _block_size(core_xyz, (reference_tree, compared_tree), max(reach, params.normal_radius))
    for start in range(0, len(core), size):  # blocks of core points
        block = slice(start, start + size)
        centres = core_xyz[block]
        block_tree = cKDTree(centres)
        normals[block] = _core_normals(block_tree, reference_tree, centres, reference.xyz, params.normal_radius)
        for suffix, tree, xyz in (("1", reference_tree, reference.xyz), ("2", compared_tree, compared_xyz)):
            mean, std, count = _cylinder_statistics(block_tree, tree, centres, xyz, normals[block], reach,
                                                    params.cylinder_radius, params.cylinder_halflength)
            stats[f"mean{suffix}"][block], stats[f"std_dev{suffix}"][block] = mean, std
            counts[f"count{suffix}"][block] = count
    both = (counts["count1"] >= 2) & (counts["count2"] >= 2)
    distance = np.where(both, stats["mean2"] - stats["mean1"], np.nan)
    uncertainty = np.full(len(core), np.nan)
    uncertainty[both] = 1.96 * (np.sqrt(stats["std_dev1"][both] ** 2 / counts["count1"][both]
                                        + stats["std_dev2"][both] ** 2 / counts["count2"][both])
                                + params.registration_error)
    significant = np.full(len(core), SIGNIFICANT_UNDEFINED, dtype=np.uint8)
    significant[both] = np.abs(distance[both]) > uncertainty[both]
    return core.with_attrs(
        distance=distance, uncertainty=uncertainty, significant=significant,
        std_dev1=stats["std_dev1"], std_dev2=stats["std_dev2"], **counts,
        normal_x=normals[:, 0], normal_y=normals[:, 1], normal_z=normals[:, 2],
    )


#: The fields ``m3c2`` adds to the core points.
M3C2_FIELDS = ("distance", "uncertainty", "significant", "std_dev1", "std_dev2", "count1", "count2",
               "normal_x", "normal_y", "normal_z")


def m3c2_halo(params: M3C2Params) -> float:
    """How far from a core point M3C2 looks (CRS units): its normal ball or the far rim of its
    cylinder, whichever reaches further."""
    return float(max(params.normal_radius, np.hypot(params.cylinder_radius, params.cylinder_halflength)))


def tiled_m3c2(reference: PointCloud, compared: PointCloud, core: PointCloud, params: M3C2Params,
               tile_size: float, executor=None, progress=None) -> PointCloud:
    """``m3c2`` tile by tile (``tiles.TileGrid`` of edge ``tile_size`` over the core points, each
    tile with the reference and compared points within ``m3c2_halo`` of it), here or on
    ``executor``: the same fields at every core point as ``m3c2`` on the whole clouds (a
    core point's result depends only on points within the halo); floats may differ in their last
    bits, the neighbours being summed in another order. ``progress`` hears the tiles done."""
    from gaussianfusion_core.tiles import TileGrid, map_tiles

    for cloud, what in ((reference, "reference"), (compared, "compared"), (core, "core")):
        if not len(cloud):
            raise InputError(None, f"the {what} cloud is empty")
    compared, core = in_common_crs(reference, compared), in_common_crs(reference, core)
    core_xyz = core.xyz_relative_to(reference.origin)
    compared_xyz = compared.xyz_relative_to(reference.origin)
    grid = TileGrid.covering(core_xyz[:, :2], tile_size, m3c2_halo(params))
    tiles, plan = zip(*grid.partition(core_xyz[:, :2]))
    jobs = [(reference.select(near_reference), compared.select(near_compared), core.select(own), params)
            for own, near_reference, near_compared in zip(plan, grid.around_each(tiles, reference.xyz[:, :2]),
                                                           grid.around_each(tiles, compared_xyz[:, :2]))]
    results = map_tiles(m3c2_of_tile, jobs, executor, progress)
    fields = {name: np.empty(len(core), dtype=results[0].attrs[name].dtype) for name in M3C2_FIELDS}
    for own, result in zip(plan, results):
        for name, values in fields.items():
            values[own] = result.attrs[name]
    return core.with_attrs(**fields)


def m3c2_of_tile(reference: PointCloud, compared: PointCloud, core: PointCloud, params: M3C2Params) -> PointCloud:
    """One tile's M3C2; a tile with no reference or no compared point near it is undefined
    throughout, as ``m3c2`` makes a core point whose cylinder is empty on a side."""
    if len(reference) and len(compared):
        return m3c2(reference, compared, core, params)
    undefined = {"significant": np.full(len(core), SIGNIFICANT_UNDEFINED, np.uint8),
                 "count1": np.zeros(len(core), np.int32), "count2": np.zeros(len(core), np.int32)}
    return core.with_attrs(**{name: undefined.get(name, np.full(len(core), np.nan)) for name in M3C2_FIELDS})


def _block_size(core_xyz: np.ndarray, trees: tuple[cKDTree, ...], radius: float, probes: int = 1000) -> int:
    """How many core points a block takes: ``BLOCK_PAIRS`` over the points a core's ball of
    ``radius`` holds in one of ``trees`` (the 95th percentile over ``probes`` cores evenly spread
    through the list, the larger of the trees': a block of dense ground stays near the budget);
    at least 64, at most ``CORE_BLOCK``."""
    if not len(core_xyz):
        return CORE_BLOCK
    probe = core_xyz[np.linspace(0, len(core_xyz) - 1, min(probes, len(core_xyz))).astype(np.intp)]
    held = max(float(np.percentile(tree.query_ball_point(probe, radius, return_length=True, workers=-1), 95))
               for tree in trees)
    return int(np.clip(BLOCK_PAIRS / max(held, 1.0), 64, CORE_BLOCK))


def _pairs(block_tree: cKDTree, tree: cKDTree, radius: float) -> tuple[np.ndarray, np.ndarray]:
    pairs = block_tree.sparse_distance_matrix(tree, radius, output_type="ndarray")
    return pairs["i"].astype(np.intp), pairs["j"].astype(np.intp)


def _core_normals(block_tree, reference_tree, centres, reference_xyz, radius) -> np.ndarray:
    """PCA normals (M, 3) at core points from reference points within ``radius``; +Z oriented."""
    core_index, point_index = _pairs(block_tree, reference_tree, radius)
    offsets = reference_xyz[point_index] - centres[core_index]
    count = np.bincount(core_index, minlength=len(centres)).astype(float)
    safe = np.maximum(count, 1)
    mean = np.column_stack([np.bincount(core_index, offsets[:, a], len(centres)) for a in range(3)]) / safe[:, None]
    second = np.empty((len(centres), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            second[:, a, b] = second[:, b, a] = np.bincount(core_index, offsets[:, a] * offsets[:, b],
                                                            len(centres)) / safe
    covariance = second - mean[:, :, None] * mean[:, None, :]
    _, vectors = np.linalg.eigh(covariance)
    normals = vectors[:, :, 0]
    normals[normals[:, 2] < 0] *= -1
    normals[count < 3] = np.nan
    return normals


def _cylinder_statistics(block_tree, tree, centres, xyz, normals, reach, radius, halflength):
    """Mean, population standard deviation and count of the points' positions along each core's
    normal, over the points inside its cylinder."""
    core_index, point_index = _pairs(block_tree, tree, reach)
    offsets = xyz[point_index] - centres[core_index]
    along = np.einsum("ij,ij->i", offsets, normals[core_index])
    radial_squared = np.einsum("ij,ij->i", offsets, offsets) - along**2
    inside = (radial_squared <= radius**2) & (np.abs(along) <= halflength) & np.isfinite(along)
    core_index, along = core_index[inside], along[inside]
    count = np.bincount(core_index, minlength=len(centres))
    safe = np.maximum(count, 1)
    mean = np.bincount(core_index, along, len(centres)) / safe
    variance = np.bincount(core_index, along**2, len(centres)) / safe - mean**2
    mean[count == 0] = np.nan
    std = np.sqrt(np.maximum(variance, 0))
    std[count == 0] = np.nan
    return mean, std, count
