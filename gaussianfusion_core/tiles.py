"""Tiles with halos: a cloud's plan cut into a square grid, each tile worked on with the points of
a halo around it, and only the tile's own points kept.

A point-local stage — one whose result at a point depends only on the points within a distance h
of it (M3C2's normal ball and cylinder, a radius search) — gives at every point of a tile the
same result on the tile plus a halo of width ≥ h as on the whole cloud; so a flight of any size
runs tile by tile, each tile in memory on its own, and the tiles can go to other processes or
machines. ``TileGrid`` cuts the plan (x, y relative to the cloud's origin, CRS units); a point on
a shared edge belongs to the tile above / to the right. ``map_tiles`` runs one function per tile,
here or on any ``concurrent.futures.Executor`` (a process pool, or Dask distributed's
``Client.get_executor()``), and gives the results in tile order; ``code_digest`` is what a
worker must match to run them. A flight-wide percentile of
values computed tile by tile (``stored_percentiles``) is taken exactly from files the tiles wrote,
never holding all of them.
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.progress import Progress


@dataclass(frozen=True)
class TileGrid:
    """Square tiles of edge ``size`` from the lower-left corner ``corner`` (2,), ``shape`` (tiles
    along x, tiles along y), each worked on with a halo of width ``halo`` (CRS units)."""

    size: float
    halo: float
    corner: tuple[float, float]
    shape: tuple[int, int]

    @classmethod
    def covering(cls, xy: np.ndarray, size: float, halo: float) -> "TileGrid":
        """The grid whose tiles cover every point of ``xy`` (N, 2)."""
        if not size > 0 or not halo >= 0:
            raise InputError(None, f"tiles need a size > 0 and a halo ≥ 0, got size {size} and halo {halo}")
        if not len(xy):
            raise InputError(None, "no points to tile")
        low, high = xy.min(axis=0), xy.max(axis=0)
        shape = np.floor((high - low) / size).astype(np.int64) + 1
        return cls(float(size), float(halo), (float(low[0]), float(low[1])), (int(shape[0]), int(shape[1])))

    @property
    def count(self) -> int:
        return self.shape[0] * self.shape[1]

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N,) int64: the tile of each point (column + row × tiles along x), −1 outside the grid."""
        cell = np.floor((xy - np.asarray(self.corner)) / self.size).astype(np.int64)
        inside = (cell >= 0).all(axis=1) & (cell[:, 0] < self.shape[0]) & (cell[:, 1] < self.shape[1])
        return np.where(inside, cell[:, 0] + cell[:, 1] * self.shape[0], -1)

    def nearest_tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N,) int64: the tile of each point, a point outside the grid taking the edge tile nearest it."""
        cell = np.floor((xy - np.asarray(self.corner)) / self.size).astype(np.int64)
        cell = np.clip(cell, 0, np.asarray(self.shape) - 1)
        return cell[:, 0] + cell[:, 1] * self.shape[0]

    def bounds(self, tile: int) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of a tile, without its halo."""
        column, row = tile % self.shape[0], tile // self.shape[0]
        xmin, ymin = self.corner[0] + column * self.size, self.corner[1] + row * self.size
        return xmin, ymin, xmin + self.size, ymin + self.size

    def tiles_meeting(self, low: np.ndarray, high: np.ndarray) -> list[int]:
        """The tiles (in tile order) whose bounds meet the box [``low``, ``high``] (2,) of the plan,
        in the grid's frame: found by their columns and rows, not by a look at every tile."""
        first = np.floor((np.asarray(low, float) - np.asarray(self.corner)) / self.size).astype(np.int64)
        last = np.floor((np.asarray(high, float) - np.asarray(self.corner)) / self.size).astype(np.int64)
        first, last = np.maximum(first, 0), np.minimum(last, np.asarray(self.shape) - 1)
        if (first > last).any():
            return []
        columns, rows = np.meshgrid(np.arange(first[0], last[0] + 1), np.arange(first[1], last[1] + 1))
        return np.sort((columns + rows * self.shape[0]).ravel()).tolist()

    def around_each(self, tiles: Sequence[int], xy: np.ndarray) -> list[np.ndarray]:
        """Indices (ascending) of the points of ``xy`` (N, 2) in each of ``tiles`` or its halo, in
        one pass: the points binned by grid cell once (cells past the grid too), each tile's halo
        gathered from the cells within its reach, so the work is proportional to the points, not
        to points × tiles."""
        if not len(xy):
            return [np.empty(0, dtype=np.intp) for _ in tiles]
        cell = np.floor((xy - np.asarray(self.corner)) / self.size).astype(np.int64)
        low = cell.min(axis=0)
        rows = int(cell[:, 1].max() - low[1]) + 1
        keys = (cell[:, 0] - low[0]) * rows + (cell[:, 1] - low[1])
        order = np.argsort(keys, kind="stable")
        present, starts, counts = np.unique(keys[order], return_index=True, return_counts=True)
        where = dict(zip(present.tolist(), zip(starts.tolist(), counts.tolist())))
        reach = int(np.ceil(self.halo / self.size))
        found = []
        for tile in tiles:
            column, row = tile % self.shape[0] - low[0], tile // self.shape[0] - low[1]
            slices = [where[key] for c in range(column - reach, column + reach + 1)
                      for r in range(max(row - reach, 0), min(row + reach, rows - 1) + 1)
                      if (key := c * rows + r) in where and 0 <= c]
            candidates = np.sort(np.concatenate([order[start:start + count] for start, count in slices])) \
                if slices else np.empty(0, dtype=np.intp)
            xmin, ymin, xmax, ymax = self.bounds(tile)
            near = xy[candidates]
            inside = ((near[:, 0] >= xmin - self.halo) & (near[:, 0] <= xmax + self.halo)
                      & (near[:, 1] >= ymin - self.halo) & (near[:, 1] <= ymax + self.halo))
            found.append(candidates[inside])
        return found

    def partition(self, xy: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        """Each non-empty tile and the indices of its own points of ``xy``, in tile order (one
        sort, so every point is in exactly one tile)."""
        tiles = self.tile_of(xy)
        if (tiles < 0).any():
            raise InputError(None, f"{int((tiles < 0).sum())} points lie outside the tile grid")
        order = np.argsort(tiles, kind="stable")
        ids, starts = np.unique(tiles[order], return_index=True)
        for tile, indices in zip(ids, np.split(order, starts[1:])):
            yield int(tile), indices

    def distance_to_edge(self, xy: np.ndarray) -> np.ndarray:
        """(N,) how far each point lies inside its own tile, to the nearest of its edges."""
        local = (xy - np.asarray(self.corner)) % self.size
        return np.minimum(local, self.size - local).min(axis=1)


def code_digest() -> str:
    """SHA-256 of this package's Python sources (every ``.py`` of ``gaussianfusion_core``, by
    path): what a process that runs tiles (a Dask worker) must hold to give this one's results."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def map_tiles(function: Callable, arguments: Sequence[tuple], executor: Executor | None = None,
              progress: Progress | None = None) -> list:
    """``function(*arguments[i])`` for each tile i, in this process or on ``executor`` (every
    tile submitted at once, the executor spreads them); the results in tile order. ``progress``
    hears stage ``tiles`` (done, total) as they finish."""
    if executor is None:
        results = []
        for done, args in enumerate(arguments, 1):
            results.append(function(*args))
            if progress:
                progress("tiles", done, len(arguments), None)
        return results
    from concurrent.futures import as_completed

    futures = [executor.submit(function, *args) for args in arguments]
    for done, _ in enumerate(as_completed(futures), 1):
        if progress:
            progress("tiles", done, len(futures), None)
    return [future.result() for future in futures]


#: Values ``stored_percentiles`` samples to place its windows, and how many standard deviations of
#: a sample quantile's rank each window spans on either side.
PERCENTILE_SAMPLE, WINDOW_SIGMAS = 1_000_000, 6.0


def stored_percentiles(files: Sequence, percentiles: Sequence[float], seed: int = 0) -> list[float]:
    """``np.percentile(values, percentiles)`` (linear) of the finite values in ``files`` (1-D
    ``.npy``, e.g. one per tile) taken together, exactly, in two passes over the files and never
    all the values in memory. The first pass counts them and draws a seeded sample of about
    ``PERCENTILE_SAMPLE``; around each rank the linear method reads (⌊q (n − 1)⌋ and the next), the
    sample places a window of values ``WINDOW_SIGMAS`` standard deviations of its rank wide (about
    12 n / √sample values: 1 % of them for a sample of a million); the second pass counts the values
    below each window and gathers those in it, whose sorted order gives the ranks exactly. A
    window that misses its rank (about one in 10⁹) is widened fourfold and the pass repeated."""
    sizes = [int(np.load(path, mmap_mode="r").size) for path in files]
    rate = min(1.0, PERCENTILE_SAMPLE / max(sum(sizes), 1))
    rng, total, sample = np.random.default_rng(seed), 0, []
    for path in files:
        values = _finite(path)
        total += len(values)
        sample.append(values[rng.random(len(values)) < rate])
    if not total:
        raise InputError(None, "no finite value to take percentiles of")
    sample = np.sort(np.concatenate(sample))
    virtual = [(total - 1) * np.true_divide(float(percentile), 100) for percentile in percentiles]
    ranks = sorted({min(max(int(np.floor(v)) + step, 0), total - 1) for v in virtual for step in (0, 1)})
    found = _ranked(files, ranks, total, sample, WINDOW_SIGMAS)
    results = []
    for v in virtual:
        previous = int(np.floor(v))
        a, b = found[min(max(previous, 0), total - 1)], found[min(previous + 1, total - 1)]
        gamma, difference = v - np.floor(v), b - a
        results.append(float(b - difference * (1 - gamma) if gamma >= 0.5 else a + difference * gamma))  # numpy's lerp
    return results


def _ranked(files: Sequence, ranks: list[int], total: int, sample: np.ndarray, sigmas: float) -> dict[int, float]:
    """Rank (from 0) → the value of that rank among the finite values of ``files``, read through a
    window about each rank placed by the ``sample``."""
    m = len(sample)
    windows = []
    for rank in ranks:
        centre = rank / max(total - 1, 1) * (m - 1)
        spread = sigmas * np.sqrt(max(m, 1) * 0.25) + 1
        low_at, high_at = int(np.floor(centre - spread)), int(np.ceil(centre + spread))
        windows.append((sample[low_at] if low_at >= 0 and m else -np.inf,
                        sample[high_at] if high_at < m else np.inf))
    below, gathered = [0] * len(ranks), [[] for _ in ranks]
    for path in files:
        values = _finite(path)
        for index, (low, high) in enumerate(windows):
            below[index] += int(np.count_nonzero(values < low))
            gathered[index].append(values[(values >= low) & (values <= high)])
    found, missed = {}, []
    for rank, count, parts in zip(ranks, below, gathered):
        window = np.sort(np.concatenate(parts))
        if count <= rank < count + len(window):
            found[rank] = float(window[rank - count])
        else:
            missed.append(rank)
    if missed:
        found.update(_ranked(files, missed, total, sample, sigmas * 4))
    return found


def _finite(path) -> np.ndarray:
    values = np.asarray(np.load(path), dtype=np.float64).ravel()
    return values[np.isfinite(values)]
