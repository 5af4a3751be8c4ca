"""Point-local stages tile by tile over a tiled file (``io.las_tiles``): each tile read with its
halo, worked on in memory, and only its own points kept; what must be flight-wide comes from
the index (the descriptors' frame: the points' mean, the ground's grid) or from a pass
over every tile (the standardisation's moments, merged). Products are written per tile with an
index, in a folder made whole under a temporary name and then renamed.

Descriptors (``embed_tiles``): pass one computes each tile's descriptor columns on tile + halo
(``features.descriptor_columns`` in the flight's ``DescriptorFrame``: its points' mean from the
index, the ground's grid from their exact bounds) and keeps its own points'
columns and their moments; pass two standardises every tile with the merged moments. A tile's
points get the whole flight's descriptors when the halo holds every point their neighbourhoods
use: the ground's reach (``DescriptorParams.ground_reach``, checked before any work) and each
point's k nearest neighbours (checked per tile: a point whose k-th neighbour lies farther than
the halo's edge fails the stage, naming the tile and the halo it needs).

Tiles run here or on any ``concurrent.futures.Executor`` (``tiles.map_tiles``: Dask distributed's
``Client.get_executor()`` from ``gaussianfusion_assets.resources.TileWorkers``); their files
must then be on a filesystem every worker reads.
"""

from __future__ import annotations

import functools
import json
from concurrent.futures import Executor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.features import (
    DESCRIPTORS,
    ColumnMoments,
    DescriptorFrame,
    DescriptorParams,
    descriptor_columns,
    standardised,
)
from gaussianfusion_core.io.atomic import atomic_folder
from gaussianfusion_core.io.las_tiles import INDEX_NAME, TiledFile, load_tiled, read_tile
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import map_tiles

#: The index of a tiled embedding, in its folder.
EMBEDDING_INDEX = "embedding.json"
#: The column of each tile's Parquet that numbers its points in the source file.
POINT_COLUMN = "point"


@dataclass(frozen=True)
class TiledEmbedding:
    """A per-tile embedding: ``encoder``, its columns' ``names`` and ``groups`` (F,), the tiles
    (``embedding_<tile>.parquet``: one row per point of the tile's own, ``POINT_COLUMN`` its
    number in the source, then the F standardised float32 columns) and the points in all."""

    encoder: str
    names: tuple[str, ...]
    groups: tuple[str, ...]
    tiles: tuple[int, ...]
    points: int

    @staticmethod
    def file_name(tile: int) -> str:
        return f"embedding_{tile}.parquet"


def embed_tiles(tiles_folder: str | Path, folder: str | Path, encoder: str,
                params: DescriptorParams = DescriptorParams(), executor: Executor | None = None,
                progress: Progress | None = None) -> TiledEmbedding:
    """The ``encoder`` (``raw`` or ``geometric``) embedding of every point of the tiled file in
    ``tiles_folder``, written per tile into ``folder`` with ``embedding.json`` (an earlier
    ``folder`` stays until the new one is whole). ``progress`` hears stage ``tiles`` per pass."""
    if encoder not in DESCRIPTORS:
        raise InputError(None, f"unknown encoder {encoder!r} for tiles (use {', '.join(DESCRIPTORS)})")
    tiles_folder, folder = Path(tiles_folder), Path(folder)
    tiled = load_tiled(tiles_folder)
    if encoder == "geometric" and tiled.grid.halo < params.ground_reach:
        raise InputError(tiles_folder / INDEX_NAME, f"the tiles' halo ({tiled.grid.halo:g}) is narrower than the "
                                                    f"ground's reach ({params.ground_reach:g}: ground_window + one "
                                                    "ground_cell): cut the file again with a wider halo")
    frame = DescriptorFrame.of_flight(tiled.low, tiled.high, tiled.mean, params)
    with atomic_folder(folder) as staging:
        tiles = [entry.tile for entry in tiled.tiles if entry.interior]
        parts = map_tiles(tile_columns, [(tiles_folder, tiled, tile, encoder, params, frame, staging) for tile in tiles],
                          executor, progress)
        names = parts[0][0] if parts else ()
        moments = functools.reduce(ColumnMoments.merged, (part for _, part in parts)) if parts else None
        map_tiles(standardise_tile, [(staging, tile, names, moments) for tile in tiles], executor, progress)
        embedding = TiledEmbedding(encoder, tuple(name for _, name in names), tuple(group for group, _ in names),
                                   tuple(tiles), tiled.points)
        (staging / EMBEDDING_INDEX).write_text(json.dumps(asdict(embedding), indent=1))
    return embedding


def tile_columns(tiles_folder: Path, tiled: TiledFile, tile: int, encoder: str, params: DescriptorParams,
                 frame: DescriptorFrame, staging: Path) -> tuple[tuple[tuple[str, str], ...], ColumnMoments]:
    """Pass one for one tile: its own points' descriptor columns (computed on tile + halo) saved
    under ``staging`` with their numbers; returns the columns' (group, name) and moments."""
    cloud, interior, numbers = read_tile(tiles_folder, tiled, tile)
    columns, reach = descriptor_columns(cloud, encoder, params, frame)
    if reach is not None:
        _check_neighbourhoods(cloud.xyz[interior], reach[interior], tiled, tile, max(params.scales))
    own = {key: np.asarray(values)[interior] for key, values in columns.items()}
    np.save(staging / f"columns_{tile}.npy", np.column_stack(list(own.values())).astype(np.float64))
    np.save(staging / f"points_{tile}.npy", numbers[interior])
    return tuple(own), ColumnMoments.of(own)


def standardise_tile(staging: Path, tile: int, names: tuple[tuple[str, str], ...], moments: ColumnMoments) -> None:
    """Pass two for one tile: its columns standardised with the flight's moments, as Parquet."""
    import pandas as pd

    values = np.load(staging / f"columns_{tile}.npy")
    embedding = standardised({key: values[:, column] for column, key in enumerate(names)}, moments)
    table = pd.DataFrame(embedding.values, columns=list(embedding.names))
    table.insert(0, POINT_COLUMN, np.load(staging / f"points_{tile}.npy"))
    table.to_parquet(staging / TiledEmbedding.file_name(tile), index=False)
    (staging / f"columns_{tile}.npy").unlink()
    (staging / f"points_{tile}.npy").unlink()


def load_tiled_embedding(folder: str | Path):
    """A tiled embedding read whole (for files that fit in memory, and tests): its index and
    (N, 1 + F) DataFrame of every tile's rows in source order."""
    import pandas as pd

    folder = Path(folder)
    index = folder / EMBEDDING_INDEX
    if not index.is_file():
        raise InputError(index, "no tiled embedding index (run embed_tiles first)")
    data = json.loads(index.read_text())
    embedding = TiledEmbedding(**{key: tuple(value) if isinstance(value, list) else value for key, value in data.items()})
    table = pd.concat([pd.read_parquet(folder / embedding.file_name(tile)) for tile in embedding.tiles])
    return embedding, table.sort_values(POINT_COLUMN, kind="stable").reset_index(drop=True)


def _check_neighbourhoods(own: np.ndarray, reach: np.ndarray, tiled: TiledFile, tile: int, k: int) -> None:
    """Fail when a point of the tile's own (``own`` (n, 3)) has its k-th nearest neighbour of the
    tile + halo (at ``reach`` (n,), in 3D) farther than the edge of the halo where the flight
    goes on past it: a point beyond that edge could be nearer (it is at least its plan distance
    away), so its neighbourhood may hold points the tile lacks."""
    xmin, ymin, xmax, ymax = tiled.grid.bounds(tile)
    halo = tiled.grid.halo
    # the room to the halo's edge on each side where the flight's points go on past it
    room = np.full(len(own), np.inf)
    for side, distance in ((tiled.low[0] < xmin - halo, own[:, 0] - (xmin - halo)),
                           (tiled.high[0] > xmax + halo, (xmax + halo) - own[:, 0]),
                           (tiled.low[1] < ymin - halo, own[:, 1] - (ymin - halo)),
                           (tiled.high[1] > ymax + halo, (ymax + halo) - own[:, 1])):
        if side:
            room = np.minimum(room, distance)
    short = reach > room
    if short.any():
        raise InputError(None, f"tile {tile}: {int(short.sum())} points have their {k} nearest neighbours "
                               f"farther than the halo reaches (up to {float(reach[short].max()):.2f} away; "
                               f"halo {halo:g}): cut the file again with a wider halo")
