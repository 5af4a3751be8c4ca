"""PLY in chunks, never whole in memory: a PLY file's vertices cut into the tiles of a
``TileGrid`` as ``las_tiles`` cuts a LAS file, into the same index (``tiles.json``) that
``las_tiles.read_tile`` reads.

``tile_ply`` goes through the vertices twice, a chunk at a time (``ply.vertex_chunks``: binary
files memory-mapped, ASCII ones parsed a chunk of rows at a time): once for the lowest corner
(the frame ``read_ply`` gives the whole: the floor of its lowest x, y, z) and once to append each
chunk's records of every tile it touches, halos included, to that tile's bucket
(``las_tiles.TileBuckets``). Each tile is then a binary PLY of the source's vertex records as they
are — property names, types and byte order (an ASCII file's as ``read_ply`` types them) — with a
comment naming its tile, its bounds and its halo, and ``tile_<n>.points.npy`` beside it; a tile
read back (``read_tile``) gives its points the coordinates and attributes of the whole file's
reading.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import CHUNK_POINTS, INDEX_NAME, TileBuckets, TiledFile
from gaussianfusion_core.io.ply import vertex_chunks, vertex_header
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import TileGrid

#: The header comment each tile file carries, before ``{"tile", "bounds", "halo"}`` as JSON.
TILE_COMMENT = "GaussianFusion tile"


def tile_ply(path: str | Path, folder: str | Path, size: float, halo: float, chunk_points: int = CHUNK_POINTS,
             progress: Progress | None = None) -> TiledFile:
    """Cut the PLY file ``path`` into tiles of edge ``size`` with halos of width ``halo`` (CRS
    units): ``folder`` gets ``tile_<n>.ply`` per non-empty tile and ``tiles.json``, written whole
    (under a temporary name, then renamed; an earlier ``folder`` stays until then). ``progress``
    hears stage ``tiling`` (points read, of all)."""
    path = Path(path)
    low, count = np.full(3, np.inf), 0
    high = np.full(2, -np.inf)
    for chunk in vertex_chunks(path, chunk_points):
        xyz = _absolute(chunk, path)
        if len(xyz):
            low, high = np.minimum(low, xyz.min(axis=0)), np.maximum(high, xyz[:, :2].max(axis=0))
        count += len(xyz)
    if not count:
        raise InputError(path, "no vertices to tile")
    origin = np.floor(low)
    grid = TileGrid.covering(np.array([low[:2], high]) - origin[:2], size, halo)
    with atomic_folder(folder) as staging:
        buckets = TileBuckets(staging, grid)
        dtype = None
        for chunk in vertex_chunks(path, chunk_points):
            dtype = chunk.dtype
            if buckets.add(chunk, _absolute(chunk, path) - origin):
                raise InputError(path, "changed while it was tiled: points lie outside its first pass's bounds")
            if progress:
                progress("tiling", buckets.read, count, None)
        if buckets.read != count:
            raise InputError(path, f"changed while it was tiled: {count} vertices, then {buckets.read}")
        made = buckets.tiles()
        for done, tile in enumerate(made, 1):
            records, numbers = buckets.take(tile, dtype)
            comment = f"{TILE_COMMENT} " + json.dumps({"tile": tile, "bounds": grid.bounds(tile), "halo": grid.halo})
            with open(staging / f"tile_{tile}.ply", "wb") as handle:
                handle.write(vertex_header(dtype, len(records), [comment]))
                handle.write(records.tobytes())
            np.save(staging / f"tile_{tile}.points.npy", numbers)
            if progress:
                progress("writing tiles", done, len(made), None)
        tiled = buckets.tiled(str(path), origin, 8, "ply")
        (staging / INDEX_NAME).write_text(tiled.to_json())
    return tiled


def _absolute(chunk: np.ndarray, path: Path) -> np.ndarray:
    """A chunk's x, y, z (n, 3) as ``read_ply`` takes them (float64); non-finite ones refused."""
    if not {"x", "y", "z"} <= set(chunk.dtype.names):
        raise InputError(path, "PLY vertices have no x/y/z properties")
    xyz = np.column_stack([chunk[axis].astype(np.float64) for axis in "xyz"])
    if len(xyz) and not np.isfinite(xyz).all():
        raise InputError(path, "coordinates contain NaN or infinity")
    return xyz
