"""LAS / LAZ in chunks, never whole in memory: a file cut into the tiles of a ``TileGrid``, each
tile with its halo, one LAZ file per tile and an index of them.

``tile_las`` streams the file's points once (laspy's chunk iterator; lazrs decompresses),
appending each chunk's points of every tile it touches (and of their halos) to that tile's bucket
of raw records, then compresses each bucket into the tile's LAZ: one chunk and one tile in memory,
one file open at a time, however many tiles. Point records
are copied as they are — the source's point format, scales, offsets and VLRs — so integer
coordinates and every attribute read back identical, and a point of a halo is the same record in
each tile that holds it. Each tile file carries a VLR (``TILE_VLR_USER_ID``) naming its tile, its
bounds and its halo, and beside it the number of each of its points in the source file
(``tile_<n>.points.npy``, int64, ascending), so that a point of a halo is found in the tile that
owns it and products per tile line up with the source's points; the index (``tiles.json``)
records the grid, the source, the exact bounds of its points and every non-empty tile with its
file and point counts.

The grid is in the frame ``read_las`` gives the whole file (CRS units relative to the floor of its
header's minimum corner), its corner one coordinate step below the header's minimum; points are placed with the same arithmetic
as ``read_las``, so a tile's points are those ``TileGrid.around_each`` picks from the whole, and
``read_tile`` gives them with the coordinates and colours the whole's reading gives.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import laspy
import numpy as np

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las import (
    LAS_READ_ERRORS,
    checked_header,
    colour_depth_of,
    colour_maximum,
    las_crs,
    read_las,
)
from gaussianfusion_core.io.ply import read_ply
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import TileGrid

#: The index of a tiled file, in its folder.
INDEX_NAME = "tiles.json"
#: The VLR each tile file carries: ``{"tile", "bounds", "halo"}`` as JSON.
TILE_VLR_USER_ID, TILE_VLR_RECORD_ID = "GaussianFusion", 1
#: Points read at a time.
CHUNK_POINTS = 1_000_000


@dataclass(frozen=True)
class TileFile:
    """One non-empty tile: its number, its file (relative to the index), the points of the tile
    and its halo (``points``) and the tile's own (``interior``)."""

    tile: int
    path: str
    points: int
    interior: int

    @property
    def numbers_path(self) -> str:
        """The file (relative to the index) of its points' numbers in the source."""
        return self.path.rsplit(".", 1)[0] + ".points.npy"


@dataclass(frozen=True)
class TiledFile:
    """A LAS/LAZ file cut into tiles: the source, its point count, the frame ``read_las`` gives
    the whole (``origin``, 3 floats) and its colour depth (bits), the lowest and highest x, y, z
    of its points in that frame (``low``, ``high``: exactly ``xyz.min(axis=0)`` and ``max`` of the
    whole read at once) and their mean (``mean``, summed chunk by chunk: the whole's
    ``xyz.mean(axis=0)`` up to rounding), the grid (in that frame) and the non-empty tiles in
    tile order."""

    source: str
    points: int
    origin: tuple[float, float, float]
    colour_depth: int
    low: tuple[float, float, float]
    high: tuple[float, float, float]
    mean: tuple[float, float, float]
    grid: TileGrid
    tiles: tuple[TileFile, ...]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "TiledFile":
        data = json.loads(text)
        grid = data.pop("grid")
        return cls(**{**data, "origin": tuple(data["origin"]), "low": tuple(data["low"]), "high": tuple(data["high"]),
                      "mean": tuple(data["mean"]),
                      "grid": TileGrid(grid["size"], grid["halo"], tuple(grid["corner"]), tuple(grid["shape"])),
                      "tiles": tuple(TileFile(**tile) for tile in data["tiles"])})


def tile_las(path: str | Path, folder: str | Path, size: float, halo: float, chunk_points: int = CHUNK_POINTS,
             progress: Progress | None = None) -> TiledFile:
    """Cut the LAS/LAZ file ``path`` into tiles of edge ``size`` with halos of width ``halo`` (CRS
    units): ``folder`` gets ``tile_<n>.laz`` per non-empty tile and ``tiles.json``, written whole
    (under a temporary name, then renamed; an earlier ``folder`` stays until then). ``progress``
    hears stage ``tiling`` (points read, of all)."""
    path = Path(path)
    checked_header(path)
    with atomic_folder(folder) as staging:
        tiled = _write_tiles(path, staging, size, halo, chunk_points, progress)
        (staging / INDEX_NAME).write_text(tiled.to_json())
    return tiled


def _write_tiles(path: Path, staging: Path, size: float, halo: float, chunk_points: int,
                 progress: Progress | None) -> TiledFile:
    """Two passes, memory bounded by a chunk and a tile: each chunk's records go to the buckets of
    the tiles they touch (``TileBuckets``); then each bucket becomes the tile's LAZ (and its
    numbers, an NPY)."""
    with laspy.open(path) as reader:
        header = reader.header
        origin = np.floor(header.mins) if header.point_count else np.zeros(3)
        count = header.scales[:2].max()   # a point may lie a rounding past its header's bounds
        grid = TileGrid.covering(np.array([header.mins[:2] - origin[:2] - count, header.maxs[:2] - origin[:2] + count]),
                                 size, halo)
        shift = header.offsets - origin
        buckets = TileBuckets(staging, grid)
        colours, dtype = 0, None
        for chunk in _chunks(reader, path, chunk_points):
            xyz = np.empty((len(chunk), 3))
            for axis, name in enumerate(("X", "Y", "Z")):   # as read_las places them
                np.multiply(chunk.array[name], header.scales[axis], out=xyz[:, axis])
                xyz[:, axis] += shift[axis]
            outside = buckets.add(chunk.array, xyz)
            if outside:
                raise InputError(path, f"{outside} points lie outside the bounds its header declares (a corrupt header)")
            dtype = chunk.array.dtype
            colours = max(colours, colour_maximum(chunk, header.point_format.dimension_names))
            if progress:
                progress("tiling", buckets.read, header.point_count, None)
    if buckets.read != header.point_count:
        raise InputError(path, f"truncated: the header declares {header.point_count} points, the file holds "
                               f"{buckets.read}")
    made = buckets.tiles()
    for done, tile in enumerate(made, 1):
        raw, numbers = buckets.take(tile, dtype)
        records = laspy.ScaleAwarePointRecord(raw, header.point_format, header.scales, header.offsets)
        with laspy.open(staging / f"tile_{tile}.laz", mode="w", header=_tile_header(header, grid, tile),
                        do_compress=True) as writer:
            writer.write_points(records)
        np.save(staging / f"tile_{tile}.points.npy", numbers)
        if progress:
            progress("writing tiles", done, len(made), None)
    return buckets.tiled(str(path), origin, colour_depth_of(colours), "laz")


class TileBuckets:
    """A file's points on their way into tiles: each chunk's records of every tile it touches
    (halos included) appended, raw, to that tile's bucket file under ``staging``, and their
    numbers in the source to another; with what the index records of them (each tile's points and
    own points, the lowest, highest and summed x, y, z in the whole file's frame, the points read)."""

    def __init__(self, staging: Path, grid: TileGrid):
        self.folder = staging / ".buckets"
        self.folder.mkdir()
        self.grid = grid
        self.points, self.interior = np.zeros(grid.count, np.int64), np.zeros(grid.count, np.int64)
        self.low, self.high, self.total = np.full(3, np.inf), np.full(3, -np.inf), np.zeros(3)
        self.read = 0

    def add(self, records: np.ndarray, xyz: np.ndarray) -> int:
        """The next chunk: ``records`` (n,) structured, as they are in the source, and their x, y, z
        (n, 3) in the whole file's frame; returns how many lie outside the grid (then none is added)."""
        own = self.grid.tile_of(xyz[:, :2])
        if (own < 0).any():
            return int((own < 0).sum())
        if len(records):
            self.low, self.high = np.minimum(self.low, xyz.min(axis=0)), np.maximum(self.high, xyz.max(axis=0))
            self.total += xyz.sum(axis=0)
        touched = tiles_within_reach(self.grid, np.unique(own))
        for tile, indices in zip(touched, self.grid.around_each(touched, xyz[:, :2])):
            if len(indices):
                with open(self.folder / f"{tile}.records", "ab") as bucket:
                    bucket.write(records[indices].tobytes())
                with open(self.folder / f"{tile}.numbers", "ab") as numbers:
                    numbers.write((indices + self.read).astype(np.int64).tobytes())
                self.points[tile] += len(indices)
                self.interior[tile] += int(np.count_nonzero(own[indices] == tile))
        self.read += len(records)
        return 0

    def tiles(self) -> list[int]:
        """The tiles that hold points, in tile order."""
        return np.flatnonzero(self.points).tolist()

    def take(self, tile: int, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
        """A tile's records (as ``dtype``) and their numbers in the source (int64, ascending); its
        buckets are removed."""
        records, numbers = self.folder / f"{tile}.records", self.folder / f"{tile}.numbers"
        taken = np.fromfile(records, dtype=dtype), np.fromfile(numbers, dtype=np.int64)
        records.unlink()
        numbers.unlink()
        return taken

    def tiled(self, source: str, origin: np.ndarray, colour_depth: int, suffix: str) -> TiledFile:
        """The index of the tiles taken (``tile_<n>.<suffix>``), once every bucket is; the bucket
        folder is removed."""
        self.folder.rmdir()
        entries = tuple(TileFile(tile, f"tile_{tile}.{suffix}", int(self.points[tile]), int(self.interior[tile]))
                        for tile in self.tiles())
        low, high = (self.low, self.high) if self.read else (np.zeros(3), np.zeros(3))
        mean = self.total / max(self.read, 1)
        return TiledFile(source, self.read, tuple(float(v) for v in origin), colour_depth,
                         *(tuple(float(v) for v in values) for values in (low, high, mean)), self.grid, entries)


def tiles_within_reach(grid: TileGrid, tiles: np.ndarray) -> list[int]:
    """``tiles`` and every tile whose halo can reach into one of them, in tile order."""
    reach = int(np.ceil(grid.halo / grid.size))
    offsets = np.arange(-reach, reach + 1)
    columns = (tiles % grid.shape[0])[:, None, None] + offsets[None, :, None]
    rows = (tiles // grid.shape[0])[:, None, None] + offsets[None, None, :]
    columns, rows = np.broadcast_arrays(columns, rows)
    inside = (columns >= 0) & (columns < grid.shape[0]) & (rows >= 0) & (rows < grid.shape[1])
    return np.unique(columns[inside] + rows[inside] * grid.shape[0]).tolist()


def _chunks(reader: laspy.LasReader, path: Path, chunk_points: int):
    """The file's points, ``chunk_points`` at a time; a read that fails is the file's error."""
    chunks = reader.chunk_iterator(chunk_points)
    while True:
        try:
            chunk = next(chunks)
        except StopIteration:
            return
        except LAS_READ_ERRORS as error:
            raise InputError(path, f"truncated or corrupt points ({error})") from None
        yield chunk


def _tile_header(source: laspy.LasHeader, grid: TileGrid, tile: int) -> laspy.LasHeader:
    """The source's header (point format, scales, offsets, VLRs) with the tile's VLR added."""
    header = copy.deepcopy(source)
    header.point_count = 0
    metadata = json.dumps({"tile": tile, "bounds": grid.bounds(tile), "halo": grid.halo}).encode()
    header.vlrs.append(laspy.VLR(TILE_VLR_USER_ID, TILE_VLR_RECORD_ID, "tile and halo", metadata))
    return header


def tile_stamp(folder: str | Path, tiled: TiledFile, tile: int) -> tuple[int, int, int]:
    """(inode, size, modification time in ns) of a tile's file: what a cache of tiles read keys
    them by, so that a file written again is read again."""
    entry = next(entry for entry in tiled.tiles if entry.tile == tile)
    status = os.stat(Path(folder) / entry.path)
    return status.st_ino, status.st_size, status.st_mtime_ns


def load_tiled(folder: str | Path) -> TiledFile:
    """The index ``tile_las`` wrote into ``folder``."""
    index = Path(folder) / INDEX_NAME
    if not index.is_file():
        raise InputError(index, "no tile index (cut the file with tile_las first)")
    return TiledFile.from_json(index.read_text())


def tiled_crs(folder: str | Path, tiled: TiledFile) -> str | None:
    """The CRS of a tiled file's points (``read_tile``'s), from its first tile's header alone; None
    for PLY tiles (PLY names none) or no tile."""
    if not tiled.tiles or tiled.tiles[0].path.endswith(".ply"):
        return None
    return las_crs(Path(folder) / tiled.tiles[0].path)


class Tile(NamedTuple):
    """A tile with its halo: ``cloud`` in the whole file's frame, ``interior`` (N,) bool: which of
    its points are the tile's own, ``numbers`` (N,) int64: each point's number in the source."""

    cloud: PointCloud
    interior: np.ndarray
    numbers: np.ndarray


def read_tile(folder: str | Path, tiled: TiledFile, tile: int) -> Tile:
    """One tile with its halo (the same coordinates and colours as ``read_las`` of the whole
    gives its points), which of them are its own (all of a tile without halo points: a product's
    tile, whose points may have been moved off its cell), and their numbers in the source."""
    entry = next((entry for entry in tiled.tiles if entry.tile == tile), None)
    if entry is None:
        raise InputError(Path(folder) / INDEX_NAME, f"tile {tile} holds no points")
    cloud = read_ply(Path(folder) / entry.path, origin=np.array(tiled.origin)) if entry.path.endswith(".ply") else \
        read_las(Path(folder) / entry.path, origin=np.array(tiled.origin), colour_depth=tiled.colour_depth)
    numbers = np.load(Path(folder) / entry.numbers_path)
    if len(numbers) != len(cloud):
        raise InputError(Path(folder) / entry.numbers_path, f"{len(numbers)} point numbers for {len(cloud)} points")
    own = np.ones(len(cloud), bool) if entry.points == entry.interior else tiled.grid.tile_of(cloud.xyz[:, :2]) == tile
    return Tile(cloud, own, numbers)
