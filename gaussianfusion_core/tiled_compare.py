"""Cloud-to-cloud metrics tile by tile, for flights larger than memory: ``compare.compare_clouds``
of a second tiled cloud moved by a transform (its registration, or none: the cloud as given) as
cloud 1 against a tiled LiDAR file as cloud 2, as the registration rows of ``integration_metrics``
have them, never either cloud whole in memory (``compare_tiles``; ``compare_moved_tiles`` for
several transforms in one pass; ``tiled_metrics_table`` for every second cloud of an alignment,
as given and registered, and every pair of the registered clouds).

Every distance is a point's to its nearest neighbour in the other cloud, found on one LiDAR tile
and its halo. Each LiDAR point is worked in its own tile; each point of the moved second cloud in
the tile whose cell holds it (beyond the grid's edge, the nearest edge tile:
``TileGrid.nearest_tile_of``). A neighbour within the halo's width of a point lies in that
tile's halo box, so every distance up to the halo (the ``reach``) is the whole clouds' exactly.
A point with no neighbour that near is counted as **beyond the reach**, its distance unknown (as
is a point of the second cloud in a grid cell that holds no LiDAR point, or more than the reach
beyond the grid's edge). Then:

- RMSE, Chamfer and Hausdorff are NaN (unknown, not a measurement) when any point of either
  cloud lies beyond the reach; otherwise they are the whole clouds' (sums up to float rounding).
- Each percentile of d₁₂ (cloud 1 to cloud 2) is exact while the ranks it reads lie below the points beyond the reach
  (taken from per-tile files, ``tiles.stored_percentiles``), else NaN.
- Precision and recall at a threshold no wider than the reach are exact; a wider threshold is
  refused.
"""

from __future__ import annotations

import math
import tempfile
from itertools import combinations
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np
from scipy.spatial import cKDTree

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.compare import DEFAULT_FSCORE_THRESHOLD, PERCENTILES, CloudComparison
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.las_tiles import TiledFile, load_tiled, read_tile, tiled_crs
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import map_tiles, stored_percentiles

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True)
class TiledComparison:
    """``compare.CloudComparison`` of two tiled clouds (``comparison``: NaN where unknown, see the
    module), the ``reach`` its distances are exact up to (CRS units: the LiDAR tiles' halo) and
    the points of each cloud whose nearest neighbour in the other lies beyond it
    (``beyond_1``: the moved cloud's, ``beyond_2``: the LiDAR's); and, when asked for, a seeded
    sample of the moved cloud with each point's distance to the nearest LiDAR point (``sample``:
    ``residual``, float32, NaN beyond the reach; see ``compare_moved_tiles``)."""

    comparison: CloudComparison
    reach: float
    beyond_1: int
    beyond_2: int
    sample: PointCloud | None = None


@dataclass(frozen=True)
class _TileSums:
    """One tile's distances summed: points worked, within the reach, Σd, Σd², the largest, and
    those within the threshold; for each direction (cloud 1 → LiDAR, LiDAR → cloud 1)."""

    points: tuple[int, int]
    within: tuple[int, int]
    total: tuple[float, float]
    squares: tuple[float, float]
    largest: tuple[float, float]
    close: tuple[int, int]


def compare_tiles(lidar_tiles: str | Path, cloud_tiles: str | Path, transform: np.ndarray | None = None,
                  threshold: float = DEFAULT_FSCORE_THRESHOLD, executor: Executor | None = None,
                  progress: Progress | None = None) -> TiledComparison:
    """``compare.compare_clouds`` of the tiled cloud in ``cloud_tiles`` moved by ``transform``
    (4 × 4, absolute; None: as it is; cloud 1) and the tiled LiDAR file in ``lidar_tiles`` (cloud
    2), tile by tile here or on ``executor`` (see the module). ``progress`` hears stage ``tiles``."""
    return compare_moved_tiles(lidar_tiles, cloud_tiles, [transform], threshold, executor, progress)[0]


def compare_moved_tiles(lidar_tiles: str | Path, cloud_tiles: str | Path, transforms: Sequence[np.ndarray | None],
                        threshold: float = DEFAULT_FSCORE_THRESHOLD, executor: Executor | None = None,
                        progress: Progress | None = None, samples: Sequence[int] = (),
                        seed: int = 0) -> list[TiledComparison]:
    """``compare_tiles`` of the cloud moved by each of ``transforms``, in one pass over the LiDAR
    tiles (each read and indexed once for all of them). For each moved cloud, ``samples`` (one
    count each, 0 for none; none when empty) asks for a seeded sample of that many of its points
    (``tiled_stages.sample_numbers``, ``seed``): the ``sample`` of each comparison, those points
    moved (in the LiDAR file's frame, in the file's order) with their distances to the LiDAR, the
    residuals of a registration as ``integrate.align_sensor_clouds`` keeps them for a whole cloud
    (NaN beyond the reach; a sampled point in a cell that holds no LiDAR point is not worked, and
    not in it)."""
    from gaussianfusion_core.tiled_stages import sample_numbers
    from gaussianfusion_core.cloud import same_crs
    from gaussianfusion_core.tiled_transfer import PlacedCloud, moved_boxes

    lidar_tiles, cloud_tiles = Path(lidar_tiles), Path(cloud_tiles)
    lidar, second = load_tiled(lidar_tiles), load_tiled(cloud_tiles)
    reach = lidar.grid.halo
    if not threshold > 0:
        raise InputError(None, f"the F-score threshold must be positive, got {threshold}")
    if threshold > reach:
        raise InputError(lidar_tiles, f"an F-score threshold of {threshold:g} reaches beyond the tiles' halo "
                                      f"({reach:g}): cut the LiDAR again with a halo of at least {threshold:g}")
    for tiled, folder in ((lidar, lidar_tiles), (second, cloud_tiles)):
        if not any(entry.interior for entry in tiled.tiles):
            raise InputError(folder, "cannot compare an empty cloud")
    crs = (tiled_crs(lidar_tiles, lidar), tiled_crs(cloud_tiles, second))
    if crs[0] and crs[1] and not same_crs(*crs):
        raise InputError(cloud_tiles, "the tiled cloud's CRS differs from the LiDAR's: compare it whole, or tile "
                                      "it in the LiDAR's CRS")
    placed = []
    for transform in transforms:
        motion = np.eye(4) if transform is None else np.asarray(transform, dtype=np.float64)
        boxes, extent = moved_boxes(second, motion, np.asarray(lidar.origin))
        placed.append(PlacedCloud("second", str(cloud_tiles), second, tuple(map(tuple, motion.tolist())), (), (),
                                  math.inf, None, crs[1] or crs[0], boxes, extent))
    points = (sum(entry.interior for entry in second.tiles), sum(entry.interior for entry in lidar.tiles))
    chosen = tuple(sample_numbers(second.points, count, seed) if count else None
                   for count in (list(samples) + [0] * len(placed))[:len(placed)])
    with tempfile.TemporaryDirectory(prefix=".distances-", dir=lidar_tiles.parent) as stored:
        by_tile = map_tiles(_compare_tile, [(str(lidar_tiles), lidar, tuple(placed), entry.tile, threshold,
                                             Path(stored), chosen) for entry in lidar.tiles], executor, progress)
        return [replace(_summed([sums[moved][0] for sums in by_tile], points, reach, threshold,
                                sorted(Path(stored).glob(f"forward_{moved}_*.npy"))),
                        sample=None if chosen[moved] is None else _sample_of([sums[moved][1] for sums in by_tile],
                                                                             lidar, placed[moved].crs))
                for moved in range(len(placed))]


def _sample_of(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], lidar: TiledFile, crs: str | None) -> PointCloud:
    """The sampled points from every tile's (numbers, positions in the LiDAR file's frame,
    distances), in the file's order."""
    numbers, xyz, residual = (np.concatenate([part[field] for part in parts]) for field in range(3))
    order = np.argsort(numbers, kind="stable")
    return PointCloud(xyz[order].reshape(-1, 3), np.asarray(lidar.origin), crs,
                      {"residual": residual[order].astype(np.float32)})


def _summed(sums: list[_TileSums], points: tuple[int, int], reach: float, threshold: float,
            forward_files: list[Path]) -> TiledComparison:
    """The comparison from every tile's sums (see the module)."""
    within = tuple(sum(part.within[side] for part in sums) for side in (0, 1))
    percentiles = _percentiles_below_reach(forward_files, points[0], within[0])
    beyond = (points[0] - within[0], points[1] - within[1])
    known = beyond == (0, 0)
    mean = [sum(part.total[side] for part in sums) / points[side] for side in (0, 1)]
    precision = sum(part.close[0] for part in sums) / points[0]
    recall = sum(part.close[1] for part in sums) / points[1]
    fscore = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    comparison = CloudComparison(
        rmse=math.sqrt(sum(part.squares[0] for part in sums) / points[0]) if known else math.nan,
        chamfer=mean[0] + mean[1] if known else math.nan,
        hausdorff=max(max(part.largest) for part in sums) if known else math.nan,
        p50=percentiles[0], p90=percentiles[1], p95=percentiles[2], p99=percentiles[3],
        precision=float(precision), recall=float(recall), fscore=float(fscore), threshold=float(threshold),
        points_1=int(points[0]), points_2=int(points[1]))
    return TiledComparison(comparison, float(reach), int(beyond[0]), int(beyond[1]))


def _percentiles_below_reach(files: list[Path], points: int, within: int) -> list[float]:
    """``PERCENTILES`` of all ``points`` distances, of which the ``within`` stored in ``files``
    are the smallest (the rest lie beyond the reach): exact where the ranks read lie below those
    beyond, else NaN. A rank r of all the values is the same rank of the stored ones, whose
    percentile is 100 r / (within − 1)."""
    ranks = [(points - 1) * percentile / 100 for percentile in PERCENTILES]
    readable = [rank for rank in ranks if within and math.ceil(rank) <= within - 1]
    found = dict(zip(readable, stored_percentiles(files, [100 * rank / max(within - 1, 1) for rank in readable])
                     if readable else []))
    return [found.get(rank, math.nan) for rank in ranks]


def _compare_tile(lidar_tiles: str, lidar: TiledFile, placed: tuple, tile: int, threshold: float,
                  stored: Path, chosen: tuple[np.ndarray | None, ...]) -> list[tuple[_TileSums, tuple]]:
    """One LiDAR tile, read and indexed once, for each moved cloud of ``placed``: the distances
    of its points in the tile's cell to the LiDAR tile + halo (those within the reach stored as
    ``forward_<moved>_<tile>.npy``), and the tile's own LiDAR points' distances to its points
    within the halo; and of its points in the cell among the ``chosen`` numbers (sorted; None:
    none), their numbers, positions and distances (NaN beyond the reach)."""
    reach = lidar.grid.halo
    cloud, interior, _ = read_tile(lidar_tiles, lidar, tile)
    origin = np.asarray(lidar.origin)
    lidar_xyz = cloud.xyz_relative_to(origin)
    lidar_tree = cKDTree(lidar_xyz)
    sums = []
    for moved, cloud_1 in enumerate(placed):
        near, numbers = cloud_1.around_numbered(lidar, tile)
        near_xyz = near.xyz_relative_to(origin)
        in_cell = lidar.grid.nearest_tile_of(near_xyz[:, :2]) == tile
        own, own_numbers = near_xyz[in_cell], numbers[in_cell]
        forward = _nearest(lidar_tree, own, reach)
        sides = [forward[np.isfinite(forward)],
                 _within(cKDTree(near_xyz) if len(near_xyz) else None, lidar_xyz[interior], reach)]
        np.save(stored / f"forward_{moved}_{tile}.npy", sides[0])
        picked = np.zeros(0, dtype=np.intp) if chosen[moved] is None else \
            np.flatnonzero(np.isin(own_numbers, chosen[moved], assume_unique=True))
        sums.append((_TileSums(points=(len(own), int(interior.sum())), within=(len(sides[0]), len(sides[1])),
                               total=tuple(float(side.sum()) for side in sides),
                               squares=tuple(float((side ** 2).sum()) for side in sides),
                               largest=tuple(float(side.max()) if len(side) else 0.0 for side in sides),
                               close=tuple(int((side <= threshold).sum()) for side in sides)),
                     (own_numbers[picked], own[picked],
                      np.where(np.isfinite(forward[picked]), forward[picked], np.nan))))
    return sums


def _nearest(tree: cKDTree | None, points: np.ndarray, reach: float) -> np.ndarray:
    """(n,) the distance of each of ``points`` to its nearest neighbour in ``tree``, inf where
    that lies beyond ``reach`` (or with no tree)."""
    if tree is None or not len(points):
        return np.full(len(points), np.inf)
    return tree.query(points, k=1, distance_upper_bound=reach, workers=-1)[0]


def _within(tree: cKDTree | None, points: np.ndarray, reach: float) -> np.ndarray:
    """The distances of ``points`` to their nearest neighbour in ``tree`` that lie within ``reach``
    (those beyond it, or with no tree, left out)."""
    distance = _nearest(tree, points, reach)
    return distance[np.isfinite(distance)]


#: Where the tiled metrics' product keeps each registered cloud's residual sample, and its points.
RESIDUAL_SAMPLE, RESIDUAL_POINTS = "{modality}_residuals.laz", 200_000

#: The columns of a tiled metrics table: ``compare.batch_table``'s, then the reach and the points
#: of each cloud beyond it.
TILED_COLUMNS = ["batch", "cloud 1", "cloud 2", "RMSE", "Chamfer", "Hausdorff", "points", "points 2", "p50", "p90",
                 "p95", "p99", "precision", "recall", "F-score", "threshold", "reach", "beyond 1", "beyond 2"]


class TiledMetrics(NamedTuple):
    """``tiled_metrics_table``'s rows (``table``, of ``TILED_COLUMNS``) and each registered
    cloud's seeded sample with its residuals (``residuals``: modality → cloud, see
    ``compare_moved_tiles``; empty when none was asked for)."""

    table: pd.DataFrame
    residuals: dict[str, PointCloud]


def tiled_metrics_table(lidar_tiles: str | Path, alignment_folder: str | Path,
                        threshold: float = DEFAULT_FSCORE_THRESHOLD, executor: Executor | None = None,
                        progress: Progress | None = None, residual_points: int = 0, seed: int = 0) -> TiledMetrics:
    """``integration_metrics``' registration and pairwise rows tile by tile, as a table of
    ``TILED_COLUMNS``: every second cloud of ``alignment_folder`` (``tiled_transfer.align_cloud_tiles``)
    before (as given) and after its registration against the LiDAR of ``lidar_tiles``
    (``registration``), then every pair of the registered clouds, the LiDAR first (``pairwise``).
    A pair is compared in its second cloud's own frame: the first moved by its registration and by
    the second's inverse, distances being the same under a rigid motion; the reach is the second
    cloud's tiles' halo. With ``residual_points``, each registered cloud's sample of that many
    points (seeded by ``seed``) comes from the same pass as its registration row."""
    import pandas as pd

    from gaussianfusion_core.tiled_transfer import load_alignments, relative_motion

    alignment_folder = Path(alignment_folder)
    alignments = load_alignments(alignment_folder)
    rows, residuals = [], {}
    for modality, alignment in alignments.items():
        results = compare_moved_tiles(lidar_tiles, alignment_folder / alignment.tiles, [None, alignment.transform],
                                      threshold, executor, progress, (0, residual_points), seed)
        rows += [_table_row("registration", name, "lidar", result)
                 for name, result in zip((f"{modality} before registration", modality), results)]
        if residual_points:
            residuals[modality] = results[1].sample
    placed = {"lidar": (Path(lidar_tiles), np.eye(4)),
              **{modality: (alignment_folder / alignment.tiles, np.asarray(alignment.transform, dtype=np.float64))
                 for modality, alignment in alignments.items()}}
    for first, second in combinations(placed, 2):
        (first_tiles, first_move), (second_tiles, second_move) = placed[first], placed[second]
        relative = relative_motion(second_move, first_move, (first, second), alignment_folder)
        rows.append(_table_row("pairwise", first, second,
                               compare_tiles(second_tiles, first_tiles, relative, threshold, executor, progress)))
    return TiledMetrics(pd.DataFrame(rows, columns=TILED_COLUMNS), residuals)


def _table_row(batch: str, first: str, second: str, result: TiledComparison) -> list:
    row = result.comparison
    return [batch, first, second, row.rmse, row.chamfer, row.hausdorff, row.points_1, row.points_2, row.p50, row.p90,
            row.p95, row.p99, row.precision, row.recall, row.fscore, row.threshold, result.reach, result.beyond_1,
            result.beyond_2]
