"""Splats tile by tile, for flights larger than memory: ``initialise.splats_from_cloud`` of a tiled
fused cloud (``tiled_stages.fuse_tiles``), each tile's splats made on their own and written as one
3DGS PLY per tile with an index (``splat_tiles``); and the readers the tiled renders share: a
tile's splats (``tile_splats``, cached) and their frame (``splats_frame``), each tile's box of centres and largest scale
(``splat_boxes``), splats of several tiles joined in their points' order (``joined_splats``) and
those of a sample of point numbers (``sampled_splats``).

A splat's covariance and density come from its k nearest LiDAR points, found on the LiDAR tile +
halo (``features.local_gaussians`` at the tile's own points, in the flight's float32 frame about
the points' mean, the neighbourhoods checked against the halo's edge as every tiled stage's
are), so they are the whole cloud's. What the whole cloud's splats take over the scene — the
density's 95th percentile that opacity divides by, and the 2nd–98th percentiles a thermal or
elevation colouring spans — comes from a first pass over the tiles, each tile's densities and
colour values stored beside the product as it is made and their percentiles taken exactly from
those files (``tiles.stored_percentiles``: never all of them in memory); the splats come from a
second pass.
"""

from __future__ import annotations

import functools
import json
import shutil
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import INDEX_NAME, TileFile, TiledFile, load_tiled, read_tile, tile_stamp
from gaussianfusion_core.io.records import read_record
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.splat.initialise import SplatParams, automatic_colouring, colour_span, spanned
from gaussianfusion_core.tiled_stages import check_neighbourhoods
from gaussianfusion_core.tiles import map_tiles, stored_percentiles

#: The record of a tiled splat product, in its folder, and the folder its first pass stores each
#: tile's densities and colour values in while it is made (``tiles.stored_percentiles`` reads them).
SPLATS_INDEX, MEASURES = "splats.json", ".measures"
#: The splats of a seeded sample of a tiled splat product's points, kept in its folder
#: (``sampled_splats`` of ``tiled_stages.sample_numbers``): the report's 3D view draws them.
SPLAT_SAMPLE = "sample.ply"


@dataclass(frozen=True)
class TiledSplats:
    """Splats per tile: the colouring used (``colour``), the neighbours of each covariance (``k``),
    the density that opacity 1 stands for (``density_reference``: the 95th percentile over the
    flight, points per CRS unit³), the span of the colour map (°C, τ or z; None for RGB and
    clusters), the tiles and the splats in all."""

    colour: str
    k: int
    density_reference: float
    colour_span: tuple[float, float] | None
    tiles: tuple[int, ...]
    splats: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"splats_{tile}.ply"


def splat_tiles(lidar_tiles: str | Path, fused_folder: str | Path, folder: str | Path,
                params: SplatParams = SplatParams(), executor: Executor | None = None,
                progress: Progress | None = None) -> TiledSplats:
    """``splats_from_cloud`` of the tiled fused cloud in ``fused_folder`` (made over the LiDAR
    tiles in ``lidar_tiles``), tile by tile: ``folder`` gets ``splats_<tile>.ply`` (3DGS PLY, the
    splats' origin the LiDAR file's frame) with ``splats_<tile>.points.npy`` (each splat's point
    number in the LiDAR file), ``tiles.json`` (a tiled file without halos) and ``splats.json``,
    written whole. ``progress`` hears stage ``tiles`` for the second pass."""
    lidar_tiles, fused_folder = Path(lidar_tiles), Path(fused_folder)
    lidar, fused = load_tiled(lidar_tiles), load_tiled(fused_folder)
    grid = lidar.grid
    if (fused.grid.size, fused.grid.corner, fused.grid.shape, fused.source) != (grid.size, grid.corner, grid.shape,
                                                                                 lidar.source):
        raise InputError(fused_folder / INDEX_NAME, f"the tiled fused cloud is not over the LiDAR tiles of "
                                                    f"{lidar_tiles} (another file or grid)")
    tiles = [entry.tile for entry in fused.tiles]
    if not tiles:
        raise InputError(fused_folder / INDEX_NAME, "the tiled fused cloud has no tiles")
    first = read_tile(fused_folder, fused, tiles[0]).cloud
    colour = automatic_colouring(first) if params.colour == "auto" else params.colour
    with atomic_folder(folder) as staging:
        measures = staging / MEASURES
        measures.mkdir()
        spans = map_tiles(_measure_tile, [(lidar_tiles, lidar, fused_folder, fused, tile, params.k, colour, measures)
                                          for tile in tiles], executor)
        splats = sum(entry.interior for entry in fused.tiles)
        if splats < params.k:
            raise InputError(fused_folder / INDEX_NAME, f"{splats} points: fewer than k = {params.k} for each "
                                                        "splat's covariance")
        reference = stored_percentiles([measures / f"density_{tile}.npy" for tile in tiles], [95])[0]
        span = spanned(colour, [measures / f"span_{tile}.npy" for tile in tiles]) if any(spans) else None
        shutil.rmtree(measures)
        map_tiles(_splat_tile, [(lidar_tiles, lidar, fused_folder, fused, tile, replace(params, colour=colour),
                                 reference, span, staging) for tile in tiles], executor, progress)
        index = replace(fused, tiles=tuple(TileFile(entry.tile, TiledSplats.file_name(entry.tile), entry.points,
                                                    entry.interior) for entry in fused.tiles))
        (staging / INDEX_NAME).write_text(index.to_json())
        record = TiledSplats(colour, params.k, reference, span, tuple(tiles), int(splats))
        (staging / SPLATS_INDEX).write_text(json.dumps(asdict(record), indent=1))
    return record


def load_tiled_splats(folder: str | Path) -> TiledSplats:
    """The record ``splat_tiles`` wrote into ``folder``."""
    record = read_record(Path(folder) / SPLATS_INDEX, TiledSplats, "no tiled splats record (run splat_tiles first)")
    return replace(record, colour_span=None if record.colour_span is None else tuple(record.colour_span))


def _tile_points(lidar_tiles: Path, lidar: TiledFile, fused_folder: Path, fused: TiledFile, tile: int, k: int):
    """The LiDAR tile with its halo, the indices of its own points, and the fused tile (its own
    points, checked to be the same)."""
    cloud, interior, numbers = read_tile(lidar_tiles, lidar, tile)
    own = np.flatnonzero(interior)
    points = read_tile(fused_folder, fused, tile)
    if not np.array_equal(points.numbers, numbers[own]):
        raise InputError(fused_folder / INDEX_NAME, f"tile {tile} does not hold LiDAR tile {tile}'s own points "
                                                    "(a fused cloud of other tiles)")
    if len(cloud) < k:
        raise InputError(lidar_tiles / INDEX_NAME, f"tile {tile} with its halo holds {len(cloud)} points, "
                                                   f"fewer than k = {k}")
    return cloud, own, points


def _measure_tile(lidar_tiles: Path, lidar: TiledFile, fused_folder: Path, fused: TiledFile, tile: int, k: int,
                  colour: str, measures: Path) -> bool:
    """A tile's own points' densities (their neighbourhoods checked against the halo) and the
    values its colouring spans, stored in ``measures`` (``density_<tile>.npy``, ``span_<tile>.npy``);
    whether the colouring spans values."""
    from gaussianfusion_core.features import local_densities

    cloud, own, points = _tile_points(lidar_tiles, lidar, fused_folder, fused, tile, k)
    density, reach = local_densities(cloud.xyz, k, at=own, centre=np.asarray(lidar.mean))
    check_neighbourhoods(cloud.xyz[own], reach, lidar, tile, k)
    np.save(measures / f"density_{tile}.npy", density)
    values = colour_span(points.cloud, colour)
    np.save(measures / f"span_{tile}.npy", np.zeros(0) if values is None else values)
    return values is not None


def _splat_tile(lidar_tiles: Path, lidar: TiledFile, fused_folder: Path, fused: TiledFile, tile: int,
                params: SplatParams, density_reference: float, span, staging: Path) -> None:
    """One tile's splats (the neighbourhoods were checked by the first pass) and their numbers."""
    from gaussianfusion_core.features import local_gaussians
    from gaussianfusion_core.splat.files import write_splats
    from gaussianfusion_core.splat.initialise import splats_from_cloud

    cloud, own, points = _tile_points(lidar_tiles, lidar, fused_folder, fused, tile, params.k)
    local = local_gaussians(cloud.xyz, params.k, at=own, centre=np.asarray(lidar.mean),
                            density_reference=density_reference)
    name = TiledSplats.file_name(tile)
    write_splats(splats_from_cloud(points.cloud, params, local=local, span=span), staging / name)
    np.save(staging / TileFile(tile, name, 0, 0).numbers_path, points.numbers)


def sampled_splats(folder: str | Path, chosen: np.ndarray, executor: Executor | None = None):
    """The splats of a tiled splat product (``splat_tiles``' ``folder``) whose point numbers are
    ``chosen`` (sorted, non-empty), in that order, one origin: what shows a flight's splats without
    reading them all (the report's 3D view of a flight fused only in tiles)."""
    index = load_tiled(folder)
    parts = [part for part in map_tiles(_sampled_tile, [(str(folder), index, entry.tile, chosen)
                                                        for entry in index.tiles if entry.interior], executor)
             if len(part[1])]
    if not parts:
        raise InputError(Path(folder) / INDEX_NAME, "no splat of the sampled points")
    return joined_splats([splats for splats, _ in parts], np.concatenate([numbers for _, numbers in parts]))


def _sampled_tile(folder: str, index: TiledFile, tile: int, chosen: np.ndarray):
    from gaussianfusion_core.tiled_stages import in_sorted

    splats, numbers = tile_splats(folder, index, tile, tile_stamp(folder, index, tile))
    kept = in_sorted(numbers, chosen)
    return splats.select(np.flatnonzero(kept)), numbers[kept]


def joined_splats(parts: list, numbers: np.ndarray):
    """Splats of several tiles (one origin, the tiled file's) as one, in the order of their point
    ``numbers`` (the concatenated parts')."""
    order = np.argsort(numbers, kind="stable")
    first = parts[0]
    joined = replace(first, centres=np.concatenate([part.centres for part in parts]),
                     log_scales=np.concatenate([part.log_scales for part in parts]),
                     quaternions=np.concatenate([part.quaternions for part in parts]),
                     opacity_logits=np.concatenate([part.opacity_logits for part in parts]),
                     sh_dc=np.concatenate([part.sh_dc for part in parts]),
                     sh_rest=np.concatenate([part.sh_rest for part in parts]),
                     extras={name: np.concatenate([part.extras[name] for part in parts]) for name in first.extras})
    return joined.select(order)


@functools.lru_cache(maxsize=9)
def tile_splats(folder: str | Path, index: TiledFile, tile: int, stamp: tuple[int, int, int]):
    """A tile's splats and their point numbers. The last nine are kept in each process (keyed by
    the file's ``stamp`` too, ``las_tiles.tile_stamp``): a render reads its neighbours', most of
    which the next one reads again."""
    from gaussianfusion_core.splat.files import read_splats

    entry = next(entry for entry in index.tiles if entry.tile == tile)
    return read_splats(Path(folder) / entry.path), np.load(Path(folder) / entry.numbers_path)


def splats_frame(folder: str | Path) -> tuple[np.ndarray, str | None]:
    """The frame of a folder of tiled splats: their origin (3,) and CRS (its first tile's)."""
    index = load_tiled(folder)
    if not index.tiles:
        raise InputError(Path(folder) / INDEX_NAME, "no tiles of splats")
    splats, _ = tile_splats(str(folder), index, index.tiles[0].tile, tile_stamp(str(folder), index, index.tiles[0].tile))
    return splats.origin, splats.crs


class SplatBox(NamedTuple):
    """A tile's splats: the lowest and highest x, y, z (3,) of their centres, in the tiled file's
    frame, and their largest standard deviation (CRS units)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]
    sigma: float


def splat_boxes(folder: str | Path, index: TiledFile, executor: Executor | None = None) -> dict[int, SplatBox]:
    """Each tile's ``SplatBox``, tile → box, in one pass (tiles without splats left out)."""
    boxes = map_tiles(_splat_box, [(str(folder), index, entry.tile) for entry in index.tiles], executor)
    return {entry.tile: box for entry, box in zip(index.tiles, boxes) if box is not None}


def _splat_box(folder: str, index: TiledFile, tile: int) -> SplatBox | None:
    splats, _ = tile_splats(folder, index, tile, tile_stamp(folder, index, tile))
    if not len(splats):
        return None
    centres = splats.centres
    return SplatBox(tuple(map(float, centres.min(axis=0))), tuple(map(float, centres.max(axis=0))),
                    float(splats.scales().max()))
