"""M3C2 change distances tile by tile, for epochs larger than memory (``change_tiles``): the
previous epoch's LiDAR and the current one's each cut into tiles with halos (``io.las_tiles``,
each on its own grid), then, for each tile of the previous epoch:

- its core points: the voxels of edge ``cylinder_radius`` whose first point is one of the tile's
  own (``compare.default_core_points``' rule, made as ``tiled_stages.downsample_tile`` makes
  them), each the centroid of its points;
- the reference: the tile with its halo;
- the compared: the current epoch's points within that halo, gathered from the current tiles
  that own them;
- ``compare.m3c2`` of those at those core points.

A core point's result depends only on the points within ``compare.m3c2_halo`` of it (its normal
ball, its cylinder's far rim), and it lies in a voxel whose first point is the tile's, so within
one voxel of the tile along x and along y: a halo of ``m3c2_halo`` + ``cylinder_radius``
(``change_reach``, checked before any tile is read) gives every core point the whole epochs'
values. Scales left at 0 come from the previous epoch's spacing as the whole flight's do: the
median nearest-neighbour distance over the seeded sample ``register.estimate_spacing`` draws,
each probe's neighbour found on its tile + halo (``tiled_stages.spacing_median``: exact below the halo).

The product is a tiled file without halos on the previous epoch's grid: ``change_<tile>.laz``
(the core points with ``compare.M3C2_FIELDS``, LAZ 1.4) with the numbers of their voxels' first
points in the previous epoch's file, ``tiles.json``, ``change.json`` (``TiledChange``),
``change.vpc`` and ``change.copc.laz`` (one COPC file), for QGIS and PDAL.
"""

from __future__ import annotations

import functools
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gaussianfusion_core.cloud import PointCloud, concat, same_crs
from gaussianfusion_core.compare import SIGNIFICANT_UNDEFINED, M3C2Params, m3c2_halo, m3c2_of_tile
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import INDEX_NAME, TileFile, TiledFile, load_tiled, read_tile, tile_stamp, tiled_crs
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.prep import voxel_centroids
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiled_stages import (
    chosen_points,
    index_laz_tiles,
    nearest_other_distances,
    spacing_median,
    spacing_probes,
    write_laz_tile,
)
from gaussianfusion_core.tiles import map_tiles


@dataclass(frozen=True)
class TiledChange:
    """A per-tile M3C2: the two epochs' files, the scales used (CRS units; ``spacing`` the previous
    epoch's, None when no scale came from it), the halo the core points need (``reach``), the tiles
    with core points, and over all of them the core points, the significant ones, the undefined
    ones and the sums of the defined distances and uncertainties (their means over the flight)."""

    previous: str
    current: str
    normal_radius: float
    cylinder_radius: float
    cylinder_halflength: float
    registration_error: float
    spacing: float | None
    reach: float
    tiles: tuple[int, ...]
    points: int
    significant: int
    undefined: int
    distance_sum: float
    uncertainty_sum: float

    @property
    def params(self) -> M3C2Params:
        return M3C2Params(self.normal_radius, self.cylinder_radius, self.cylinder_halflength, self.registration_error)

    @property
    def mean_distance(self) -> float:
        """The mean M3C2 distance of the defined core points (NaN when none is)."""
        defined = self.points - self.undefined
        return self.distance_sum / defined if defined else float("nan")

    @property
    def mean_uncertainty(self) -> float:
        defined = self.points - self.undefined
        return self.uncertainty_sum / defined if defined else float("nan")

    @staticmethod
    def file_name(tile: int) -> str:
        return f"change_{tile}.laz"


#: The record of a tiled M3C2, its virtual point cloud and its COPC file, in its folder.
CHANGE_INDEX, CHANGE_VPC, CHANGE_COPC = "change.json", "change.vpc", "change.copc.laz"


def change_reach(params: M3C2Params) -> float:
    """The halo (CRS units) the previous epoch's tiles need for ``params`` (resolved): how far
    along x or y from a tile the points its core points use can lie."""
    return m3c2_halo(params) + params.cylinder_radius


def change_tiles(previous_tiles: str | Path, current_tiles: str | Path, folder: str | Path, params: M3C2Params,
                 executor: Executor | None = None, progress: Progress | None = None) -> TiledChange:
    """M3C2 distances of the current epoch (the tiled file in ``current_tiles``) against the
    previous one (``previous_tiles``) at the previous epoch's voxels of the cylinder radius,
    tile by tile here or on ``executor``: at every core point the values ``compare.m3c2`` gives
    on the whole epochs (floats up to the order their neighbours are summed in). ``params``' scales
    that are None or 0 come from the previous epoch's spacing. Written into ``folder`` (an earlier
    one stays until the new one is whole). ``progress`` hears stage ``tiles``."""
    previous_tiles, current_tiles, folder = Path(previous_tiles), Path(current_tiles), Path(folder)
    previous, current = load_tiled(previous_tiles), load_tiled(current_tiles)
    _check_same_crs(previous_tiles, previous, current_tiles, current)
    spacing = None
    if not (params.normal_radius and params.cylinder_radius and params.cylinder_halflength):
        spacing = tiled_spacing(previous_tiles, previous, executor)
    resolved = params.resolved(spacing or 0.0)
    reach = change_reach(resolved)
    if previous.grid.halo < reach:
        raise InputError(previous_tiles / INDEX_NAME,
                         f"the previous epoch's halo ({previous.grid.halo:g}) is narrower than M3C2 reaches "
                         f"({reach:.2f}: normal radius {resolved.normal_radius:.3g}, cylinder "
                         f"{resolved.cylinder_radius:.3g} × {resolved.cylinder_halflength:.3g}): cut it again "
                         "with a wider halo")
    tiles = [entry.tile for entry in previous.tiles if entry.interior]
    with atomic_folder(folder) as staging:
        parts = map_tiles(change_tile, [(previous_tiles, previous, tile, current_tiles, current, resolved, reach,
                                         staging) for tile in tiles], executor, progress)
        kept = [(tile, part) for tile, part in zip(tiles, parts) if part.points]
        points = sum(part.points for _, part in kept)
        index = replace(previous, grid=replace(previous.grid, halo=0.0), points=points, tiles=tuple(
            TileFile(tile, TiledChange.file_name(tile), part.points, part.points) for tile, part in kept))
        if kept:
            index = replace(index, low=tuple(np.min([part.low for _, part in kept], axis=0).tolist()),
                            high=tuple(np.max([part.high for _, part in kept], axis=0).tolist()),
                            mean=tuple((np.sum([part.xyz_sum for _, part in kept], axis=0) / points).tolist()))
        change = TiledChange(previous.source, current.source, resolved.normal_radius, resolved.cylinder_radius,
                             resolved.cylinder_halflength, resolved.registration_error, spacing, reach,
                             tuple(tile for tile, _ in kept), points,
                             sum(part.significant for _, part in kept), sum(part.undefined for _, part in kept),
                             float(sum(part.distance_sum for _, part in kept)),
                             float(sum(part.uncertainty_sum for _, part in kept)))
        index_laz_tiles(staging, index, (CHANGE_INDEX, change), CHANGE_VPC, CHANGE_COPC, executor, progress)
    return change


def tiled_spacing(folder: Path, tiled: TiledFile, executor: Executor | None = None) -> float:
    """``register.estimate_spacing`` of a tiled file: the median distance from each point of its
    seeded sample (``tiled_stages.spacing_probes``) to its nearest neighbour, found on the
    point's tile + halo (``tiled_stages.spacing_median``)."""
    if tiled.points < 2:
        raise InputError(folder / INDEX_NAME, f"{tiled.points} point: a spacing needs at least 2")
    chosen = spacing_probes(tiled)
    parts = map_tiles(_nearest_distances, [(folder, tiled, entry.tile, chosen) for entry in tiled.tiles
                                           if entry.interior], executor)
    return spacing_median(np.concatenate(parts), tiled, folder)


def _nearest_distances(folder: Path, tiled: TiledFile, tile: int, chosen: np.ndarray | None) -> np.ndarray:
    """The distances from the tile's own points among ``chosen`` (numbers, sorted; None: every
    point) to their nearest other point of the tile + halo (``nearest_other_distances``)."""
    cloud, interior, numbers = read_tile(folder, tiled, tile)
    own = np.flatnonzero(interior)
    return nearest_other_distances(cloud, own if chosen is None else chosen_points(own, numbers, chosen), tiled, tile)


class TileChange(NamedTuple):
    """What one tile's M3C2 adds to the flight's record: its core points, the significant and the
    undefined ones, the sums of the defined distances and uncertainties, and the core points'
    lowest, highest and summed x, y, z (3,) in the previous epoch's frame."""

    points: int
    significant: int
    undefined: int
    distance_sum: float
    uncertainty_sum: float
    low: np.ndarray
    high: np.ndarray
    xyz_sum: np.ndarray


def change_tile(previous_tiles: Path, previous: TiledFile, tile: int, current_tiles: Path, current: TiledFile,
                params: M3C2Params, reach: float, staging: Path) -> TileChange:
    """One previous tile's core points with their M3C2 fields, written as LAZ under ``staging``
    with their voxels' first points' numbers."""
    reference, interior, numbers = read_tile(previous_tiles, previous, tile)
    first, centroids = voxel_centroids(reference.xyz, params.cylinder_radius)
    mine = np.flatnonzero(interior[first])
    order = mine[np.argsort(numbers[first[mine]], kind="stable")]
    if not len(order):
        return TileChange(0, 0, 0, 0.0, 0.0, np.zeros(3), np.zeros(3), np.zeros(3))
    core = PointCloud(centroids[order], reference.origin, reference.crs, {}, reference.meta)
    xmin, ymin, xmax, ymax = previous.grid.bounds(tile)
    low = np.array([xmin - reach, ymin - reach]) + np.asarray(previous.origin[:2])
    high = np.array([xmax + reach, ymax + reach]) + np.asarray(previous.origin[:2])
    compared = points_within(current_tiles, current, low, high)
    result = m3c2_of_tile(reference.without_attrs(*reference.attrs), compared, core, params)
    write_laz_tile(result, numbers[first[order]], staging, tile, TiledChange.file_name(tile))
    significant = result.attrs["significant"]
    defined = significant != SIGNIFICANT_UNDEFINED
    return TileChange(len(result), int((significant == 1).sum()), int((~defined).sum()),
                      float(result.attrs["distance"][defined].sum()), float(result.attrs["uncertainty"][defined].sum()),
                      result.xyz.min(axis=0), result.xyz.max(axis=0), result.xyz.sum(axis=0))


def points_within(folder: Path, tiled: TiledFile, low: np.ndarray, high: np.ndarray) -> PointCloud:
    """A tiled file's points whose x, y (absolute, CRS units) lie in the box [``low``, ``high``]
    (2,), gathered from the tiles that own them, in the file's frame without attributes; an empty
    cloud when none does."""
    origin = np.asarray(tiled.origin[:2])
    held = {entry.tile for entry in tiled.tiles if entry.interior}
    parts = []
    for tile in tiled.grid.tiles_meeting(low - origin, high - origin):
        if tile in held:
            own = _own_xyz(str(folder), tiled, tile, tile_stamp(folder, tiled, tile))
            xy = own.xyz[:, :2] + origin
            parts.append(own.select(np.flatnonzero(((xy >= low) & (xy <= high)).all(axis=1))))
    if not parts:
        return PointCloud(np.zeros((0, 3)), np.asarray(tiled.origin, dtype=float), None, {}, {})
    return concat(parts)


@functools.lru_cache(maxsize=9)
def _own_xyz(folder: str, tiled: TiledFile, tile: int, stamp: tuple[int, int, int]) -> PointCloud:
    """A tile's own points without attributes. The last nine are kept in each process (keyed by
    the file's ``stamp`` too): the current tiles a previous tile's halo reaches, most of which the
    next tile in its row reads again."""
    cloud, interior, _ = read_tile(folder, tiled, tile)
    own = cloud.select(np.flatnonzero(interior))
    return own.without_attrs(*own.attrs)


def _check_same_crs(previous_tiles: Path, previous: TiledFile, current_tiles: Path, current: TiledFile) -> None:
    """Fail in one line when the two epochs' files name different CRSs: their tiles are matched
    by coordinates."""
    first = [tiled_crs(folder, tiled) for folder, tiled in ((previous_tiles, previous), (current_tiles, current))]
    if not same_crs(*first):
        raise InputError(current_tiles / INDEX_NAME, f"the current epoch is in {first[1]}, the previous one in "
                                                     f"{first[0]}: reproject one first (the tiles match by coordinates)")


def load_tiled_change(folder: str | Path) -> tuple[TiledChange, PointCloud, np.ndarray]:
    """A tiled M3C2 read whole (for files that fit in memory, and tests): its record, every
    tile's core points in one cloud (the previous epoch's frame) and their voxels' first points'
    numbers in its file, in the order of those numbers."""
    folder = Path(folder)
    change = read_record(folder / CHANGE_INDEX, TiledChange, "no tiled change record (run change_tiles first)")
    index = load_tiled(folder)
    parts = [read_tile(folder, index, tile) for tile in change.tiles]
    if not parts:
        return change, PointCloud(np.zeros((0, 3)), np.asarray(index.origin, dtype=float), None, {}, {}), \
            np.zeros(0, dtype=np.int64)
    numbers = np.concatenate([part.numbers for part in parts])
    order = np.argsort(numbers, kind="stable")
    return change, concat([part.cloud for part in parts]).select(order), numbers[order]
