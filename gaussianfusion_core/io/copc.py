"""COPC (Cloud Optimized Point Cloud, copc.io 1.0): a product of LAZ tiles written again as one
LAZ 1.4 file whose points are grouped in the nodes of an octree, one LAZ chunk each, so that QGIS,
PDAL (``readers.copc``), potree and laspy's ``CopcReader`` read only the part in view, at the
detail it needs. The file is written by copclib (copc-lib's bindings), tile by tile, never whole
in memory.

**The octree.** Its cube starts at the tile grid's corner (moved down by whole tiles where points
lie below it) and the lowest z, and its edge is the tile edge times the smallest power of two that
covers every point, so the nodes at depth ``tile_depth`` are the grid's tiles (in x and y). A
node keeps one point, a seeded random choice, of each cell of a ``NODE_GRID``³ grid over it and
passes the others to its children; from ``tile_depth`` on, a node of at most ``NODE_POINTS``
points (or at ``MAX_DEPTH``) keeps them all. A grid cell of the seven depths above ``tile_depth``
lies in one tile (its edge divides the tile's; higher up, over more than 128 tiles along an edge,
a cell keeps one point of each tile it spans), so each tile makes its part of every node on its
own, in its worker: the nodes inside it compressed (copclib), the points of the nodes above it
kept in a scratch file that is gathered node by node at the end. A point that lies outside its own
tile's cell (a moved cloud's) stops in the deepest node above the tiles.

**Every field kept.** Point records are copied byte for byte (point formats 6, 7 and 8; 9 and 10
lose their waveform packet fields, which point into a waveform file COPC does not carry), with the
tiles' scales and offsets, so integer coordinates and every attribute read back identical; the
CRS is kept as WKT. copclib's bindings build an extra-bytes VLR only as N one-byte fields
(``EbVlr(N)``), but read any from a file: so the tiles' own VLR is given to copclib through a
one-point COPC whose one-byte descriptors are replaced by the tiles' (``_copclib_extra_bytes``).
The tiles' other VLRs (their tile record, a stage's record) stay in the LAZ tiles.
"""

from __future__ import annotations

import shutil
import struct
import tempfile
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import laspy
import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.atomic import atomic_path
from gaussianfusion_core.io.las_tiles import TiledFile, load_tiled, tiled_crs
from gaussianfusion_core.progress import Progress
from gaussianfusion_core.tiles import map_tiles

#: Cells along each edge of a node's sampling grid (PDAL's and untwine's 128) and the most points
#: a node below the tiles' depth holds before it passes points on; the deepest depth (its grid's
#: 2¹⁴ × 128 = 2²¹ cells along an edge number each cell in 63 bits; its nodes are 2⁻¹⁴ of the cube).
NODE_GRID, NODE_POINTS, MAX_DEPTH = 128, 100_000, 14
#: The point format COPC holds for each LAS 1.4 format (6–8 as they are; 9, 10 without waveforms).
COPC_POINT_FORMAT = {6: 6, 7: 7, 8: 8, 9: 6, 10: 7}
#: The LAS header's global-encoding bit that says the CRS is WKT (COPC requires it).
WKT_BIT = 16
#: Bytes of a VLR's header and of one extra-bytes descriptor (LAS 1.4 R15).
VLR_HEADER_BYTES, EXTRA_BYTES_DESCRIPTOR = 54, 192
#: Byte offsets, in a descriptor, of its field's data type, minimum and maximum.
DATA_TYPE_AT, MINIMUM_AT, MAXIMUM_AT = 2, 64, 88


@dataclass(frozen=True)
class OctreeCube:
    """The octree's cube: its lowest corner ``low`` (3,) and edge ``span`` in the tiles' frame
    (CRS units relative to ``origin`` (3,), as ``read_las`` gives the whole), and the depth whose
    nodes are the grid's tiles (``tile_depth``; their edge is the tile edge)."""

    low: tuple[float, float, float]
    span: float
    tile_depth: int
    origin: tuple[float, float, float]

    def cell_at(self, xyz: np.ndarray, depth: int, cells: int = 1) -> np.ndarray:
        """(N, 3) int64: the cell of each point of ``xyz`` (N, 3, in the tiles' frame) in a grid of
        ``cells`` cells along each edge of each node at ``depth``."""
        edge = self.span / (2**depth * cells)
        return np.clip(np.floor((xyz - np.asarray(self.low)) / edge).astype(np.int64), 0, 2**depth * cells - 1)

    def in_frame(self, las: laspy.LasData) -> np.ndarray:
        """(N, 3) float64: a file's points in the tiles' frame, with ``read_las``'s arithmetic (so a
        point on a tile's edge falls in the tile that holds it)."""
        header = las.header
        return np.column_stack([las.points.array[name] * header.scales[axis] + (header.offsets[axis] - self.origin[axis])
                                for axis, name in enumerate(("X", "Y", "Z"))])


@dataclass(frozen=True)
class CopcFile:
    """A COPC written from LAZ tiles: its points, its octree's nodes and deepest depth, the depth of
    the nodes that are tiles, the root's point spacing (CRS units: its edge / ``NODE_GRID``)."""

    points: int
    nodes: int
    depth: int
    tile_depth: int
    spacing: float


def octree_cube(index: TiledFile, low: np.ndarray, high: np.ndarray) -> OctreeCube:
    """The cube over the points of a tiled product whose lowest and highest x, y, z (CRS units)
    are ``low`` and ``high`` (3,), its corner the grid's (``index.grid``, in the index's frame),
    moved down by whole tiles where points lie below it."""
    size, origin = index.grid.size, np.asarray(index.origin, dtype=np.float64)
    low, high = low - origin, high - origin
    corner = np.asarray(index.grid.corner, dtype=np.float64)
    corner = corner - size * np.ceil(np.maximum(corner - low[:2], 0) / size)
    cube_low = np.r_[corner, low[2]]
    reach = float(np.max(high - cube_low))
    tile_depth = 0
    while size * 2**tile_depth <= reach:  # a point on the far face would lie in no cell
        tile_depth += 1
    return OctreeCube(tuple(map(float, cube_low)), float(size * 2**tile_depth), tile_depth, tuple(map(float, origin)))


def node_keys(xyz: np.ndarray, cube: OctreeCube, own_cell: tuple[int, int], seed: int) -> np.ndarray:
    """(N, 4) int64: the octree node (depth, x, y, z) of each point of one tile, ``xyz`` (N, 3)
    in the tiles' frame, whose cell at the tiles' depth is ``own_cell`` (x, y). Depth by depth, the points
    not yet placed are ordered by a seeded permutation and the first in each cell of their node's
    sampling grid stays there; the others go on (all of them stay in a node, from the tiles' depth
    on, of at most ``NODE_POINTS``, and at ``MAX_DEPTH``). A point outside its tile's cell goes no
    deeper than the depth above the tiles."""
    keys = np.empty((len(xyz), 4), dtype=np.int64)
    remaining = np.random.default_rng(seed).permutation(len(xyz))
    tile_cell = cube.cell_at(xyz, cube.tile_depth)[:, :2]
    stray = (tile_cell != np.asarray(own_cell)).any(axis=1) if cube.tile_depth else np.zeros(len(xyz), bool)
    for depth in range(MAX_DEPTH + 1):
        if not remaining.size:
            break
        cell = cube.cell_at(xyz[remaining], depth, NODE_GRID)
        node = cell // NODE_GRID   # the node holding each sampling cell, so a cell never straddles two
        _, first = np.unique(_flat(cell, 2**depth * NODE_GRID), return_index=True)
        stays = np.zeros(len(remaining), dtype=bool)
        stays[first] = True
        if depth >= cube.tile_depth:
            _, node_of, counts = np.unique(_flat(node, 2**depth), return_inverse=True, return_counts=True)
            stays |= (counts[node_of] <= NODE_POINTS) | (depth == MAX_DEPTH)
        elif depth == cube.tile_depth - 1:
            stays |= stray[remaining]
        keys[remaining[stays], 0] = depth
        keys[remaining[stays], 1:] = node[stays]
        remaining = remaining[~stays]
    return keys


def _flat(cells: np.ndarray, per_edge: int) -> np.ndarray:
    """(N,) int64: one number per cell of ``cells`` (N, 3) of a grid ``per_edge`` (≤ 2²¹) cells wide."""
    return (cells[:, 0] * per_edge + cells[:, 1]) * per_edge + cells[:, 2]


def write_copc(folder: str | Path, path: str | Path, executor: Executor | None = None,
               progress: Progress | None = None, seed: int = 0) -> CopcFile:
    """The LAZ tiles without halos in ``folder`` (a tiled product's ``tiles.json``: the same point
    format, scales, offsets and fields in every tile) as one COPC file ``path``, atomically: each
    tile's nodes made where ``map_tiles`` runs it (on ``executor``'s workers), the nodes above the
    tiles gathered here one at a time. ``progress`` hears stage ``tiles``."""
    import copclib

    folder, path = Path(folder), Path(path)
    index = load_tiled(folder)
    files = [folder / entry.path for entry in index.tiles]
    if not files:
        raise InputError(folder, "no tile to write as COPC")
    layout = _common_layout(files)
    cube = octree_cube(index, layout.low, layout.high)
    scratch = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        extra_bytes = _copclib_extra_bytes(layout, scratch)
        arguments = [(file, cube, _own_cell(index, cube, entry.tile), layout.point_format, seed + entry.tile,
                      scratch / f"tile_{entry.tile}") for file, entry in zip(files, index.tiles)]
        parts = map_tiles(tile_nodes, arguments, executor, progress)
        with atomic_path(path) as temporary:
            config = copclib.CopcConfigWriter(layout.point_format, copclib.Vector3(*layout.scales),
                                              copclib.Vector3(*layout.offsets), tiled_crs(folder, index) or "",
                                              extra_bytes)
            writer = copclib.FileWriter(str(temporary), config)
            _describe(writer.copc_config, layout, cube)
            keys = _write_nodes(writer, parts)
            writer.Close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return CopcFile(layout.points, len(keys), int(keys[:, 0].max()), cube.tile_depth, cube.span / NODE_GRID)


@dataclass(frozen=True)
class TilesLayout:
    """What every tile of a product shares, as COPC will hold it: point format (COPC's), scales,
    offsets, extra-bytes descriptors (bytes, the VLR's records) and their bytes per point, global
    encoding and creation date; and over the tiles, their points, lowest and highest x, y, z and
    points by return number (1–15)."""

    point_format: int
    scales: tuple[float, float, float]
    offsets: tuple[float, float, float]
    extra_bytes: bytes
    extra_size: int
    global_encoding: int
    date: tuple[int, int]
    points: int
    low: np.ndarray
    high: np.ndarray
    by_return: tuple[int, ...]

    def shared(self) -> tuple:
        """What every tile must have alike: point format, scales, offsets, fields (their
        descriptors but for the ranges of their values)."""
        return self.point_format, self.scales, self.offsets, _without_ranges(self.extra_bytes)


def _common_layout(files: Sequence[Path]) -> TilesLayout:
    """The layout the tiles ``files`` share (headers only), over all their points; a tile that
    differs fails in one line."""
    layouts = [_tile_layout(file) for file in files]
    for file, layout in zip(files, layouts):
        if layout.shared() != layouts[0].shared():
            raise InputError(file, "its point format, scales, offsets or fields differ from the first tile's "
                                   f"({files[0].name}): COPC holds one layout")
    return replace(layouts[0], extra_bytes=_union_of_ranges([layout.extra_bytes for layout in layouts]),
                   points=sum(layout.points for layout in layouts),
                   low=np.min([layout.low for layout in layouts], axis=0),
                   high=np.max([layout.high for layout in layouts], axis=0),
                   by_return=tuple(map(int, np.sum([layout.by_return for layout in layouts], axis=0))))


def _tile_layout(file: Path) -> TilesLayout:
    """One LAZ tile's layout, from its header."""
    with laspy.open(file) as reader:
        header = reader.header
    if header.point_format.id not in COPC_POINT_FORMAT:
        raise InputError(file, f"point format {header.point_format.id}: COPC holds LAS 1.4 formats 6–10 only")
    extra = [vlr for vlr in header.vlrs if isinstance(vlr, laspy.vlrs.known.ExtraBytesVlr)]
    date = header.creation_date
    return TilesLayout(COPC_POINT_FORMAT[header.point_format.id], tuple(map(float, header.scales)),
                       tuple(map(float, header.offsets)), extra[0].record_data_bytes() if extra else b"",
                       header.point_format.num_extra_bytes, int(header.global_encoding.value),
                       (date.timetuple().tm_yday, date.year) if date else (0, 0), header.point_count,
                       np.asarray(header.mins, dtype=np.float64), np.asarray(header.maxs, dtype=np.float64),
                       tuple(map(int, header.number_of_points_by_return)))


def _without_ranges(descriptors: bytes) -> bytes:
    """Extra-bytes ``descriptors`` with each field's minimum and maximum zeroed."""
    records = np.frombuffer(descriptors, dtype=np.uint8).reshape(-1, EXTRA_BYTES_DESCRIPTOR).copy()
    records[:, MINIMUM_AT:MINIMUM_AT + 8] = records[:, MAXIMUM_AT:MAXIMUM_AT + 8] = 0
    return records.tobytes()


def _union_of_ranges(tiles: Sequence[bytes]) -> bytes:
    """The first tile's extra-bytes descriptors with each field's minimum and maximum (as the data
    type reads them: unsigned, signed or floating) the lowest and highest of every tile's."""
    records = np.stack([np.frombuffer(descriptors, dtype=np.uint8).reshape(-1, EXTRA_BYTES_DESCRIPTOR)
                        for descriptors in tiles])
    union = records[0].copy()
    for field, data_type in enumerate(union[:, DATA_TYPE_AT]):
        kind = "<u8" if data_type in (1, 3, 5, 7) else "<i8" if data_type in (2, 4, 6, 8) else "<f8"
        for at, pick in ((MINIMUM_AT, np.min), (MAXIMUM_AT, np.max)):
            values = records[:, field, at:at + 8].copy().view(kind).ravel()
            union[field, at:at + 8] = np.asarray([pick(values)], dtype=kind).view(np.uint8)
    return union.tobytes()


def _own_cell(index: TiledFile, cube: OctreeCube, tile: int) -> tuple[int, int]:
    """A tile's cell (x, y) among the octree's nodes at the tiles' depth: the one its centre is in."""
    xmin, ymin, xmax, ymax = index.grid.bounds(tile)
    centre = np.array([[(xmin + xmax) / 2, (ymin + ymax) / 2, cube.low[2]]])
    cell = cube.cell_at(centre, cube.tile_depth)[0]
    return int(cell[0]), int(cell[1])


@dataclass(frozen=True)
class TileNodes:
    """One tile's part of the octree: its nodes below the tiles' depth compressed, back to back in
    a scratch file (``fine_path``; per node its key (d, x, y, z), points and bytes), and its points
    of the nodes above, their raw records in a scratch ``.npy`` (``coarse_path``, (M, record bytes)
    int8, ordered by node) with their nodes' keys (K, 4) and points (K,)."""

    fine_path: str
    fine_keys: tuple[tuple[int, int, int, int], ...]
    fine_points: tuple[int, ...]
    fine_bytes: tuple[int, ...]
    coarse_path: str
    coarse_keys: np.ndarray
    coarse_points: np.ndarray


def tile_nodes(file: Path, cube: OctreeCube, own_cell: tuple[int, int], point_format: int, seed: int,
               scratch: Path) -> TileNodes:
    """One tile's part of the octree (``node_keys``), its nodes below the tiles' depth compressed
    with copclib, its points of the nodes above kept raw: written under ``scratch`` (a path stem)."""
    import copclib

    las = laspy.read(file, laz_backend=laspy.LazBackend.LazrsParallel)
    if las.point_format.id != point_format:
        las = laspy.convert(las, point_format_id=point_format)
    keys = node_keys(cube.in_frame(las), cube, own_cell, seed)
    order = np.lexsort(keys.T[::-1])
    keys, records = keys[order], las.points.array[order].view(np.int8).reshape(len(order), -1)
    starts = np.flatnonzero(np.r_[True, (np.diff(keys, axis=0) != 0).any(axis=1)])
    ends = np.r_[starts[1:], len(keys)]
    coarse = keys[starts, 0] < cube.tile_depth
    fine_path, coarse_path = scratch.with_name(scratch.name + ".fine"), scratch.with_name(scratch.name + ".npy")
    fine_bytes = []
    with open(fine_path, "wb") as out:
        for start, end in zip(starts[~coarse], ends[~coarse]):
            compressed = copclib.CompressBytes(copclib.VectorChar(records[start:end].reshape(-1)), point_format,
                                               las.point_format.num_extra_bytes)
            data = np.asarray(compressed, dtype=np.int8).tobytes()
            out.write(data)
            fine_bytes.append(len(data))
    coarse_end = ends[coarse][-1] if coarse.any() else 0
    np.save(coarse_path, records[:coarse_end])
    return TileNodes(str(fine_path), tuple(tuple(map(int, key)) for key in keys[starts[~coarse]]),
                     tuple(int(n) for n in (ends - starts)[~coarse]), tuple(fine_bytes), str(coarse_path),
                     keys[starts[coarse]], (ends - starts)[coarse])


def _write_nodes(writer, parts: Sequence[TileNodes]) -> np.ndarray:
    """Every node of ``parts`` into the COPC ``writer``: each tile's compressed nodes as they are,
    then each node above the tiles from its points in every tile (read from the scratch files, one
    node at a time). Returns the nodes' keys (K, 4)."""
    import copclib

    written = []
    for part in parts:
        with open(part.fine_path, "rb") as compressed:
            for key, points, size in zip(part.fine_keys, part.fine_points, part.fine_bytes):
                data = np.frombuffer(compressed.read(size), dtype=np.int8)
                writer.AddNodeCompressed(copclib.VoxelKey(*key), copclib.VectorChar(data), points)
                written.append(key)
    pieces: dict[tuple[int, ...], list[tuple[int, int, int]]] = {}
    for number, part in enumerate(parts):
        ends = np.cumsum(part.coarse_points)
        for key, end, points in zip(part.coarse_keys.tolist(), ends.tolist(), part.coarse_points.tolist()):
            pieces.setdefault(tuple(key), []).append((number, end - points, end))
    records = [np.load(part.coarse_path, mmap_mode="r") for part in parts]
    for key in sorted(pieces):
        held = np.concatenate([records[number][start:end] for number, start, end in pieces[key]])
        writer.AddNode(copclib.VoxelKey(*key), copclib.VectorChar(held.reshape(-1)))
        written.append(key)
    return np.asarray(written, dtype=np.int64).reshape(-1, 4)


def _describe(config, layout: TilesLayout, cube: OctreeCube) -> None:
    """The COPC header's bounds, points by return, encoding and date (the tiles'), and its
    octree's cube and root spacing (``COPC info``)."""
    import copclib

    header = config.las_header
    header.min, header.max = copclib.Vector3(*map(float, layout.low)), copclib.Vector3(*map(float, layout.high))
    header.points_by_return = list(layout.by_return)
    header.global_encoding = layout.global_encoding | WKT_BIT
    header.creation_day, header.creation_year = layout.date
    header.generating_software = "GaussianFusion"
    info = config.copc_info
    half = cube.span / 2
    info.center_x, info.center_y, info.center_z = (np.asarray(cube.low) + np.asarray(cube.origin) + half).tolist()
    info.halfsize, info.spacing = half, cube.span / NODE_GRID


def _copclib_extra_bytes(layout: TilesLayout, scratch: Path):
    """copclib's ``EbVlr`` for the tiles' extra-bytes descriptors: a one-point COPC is written
    with ``EbVlr(extra bytes)`` (one-byte fields), its VLR's descriptors replaced by the tiles'
    (the VLR shrinks; the bytes it frees and copclib's extents VLR, whose count follows the
    fields, become VLRs of ours), and read back by copclib."""
    import copclib

    if not layout.extra_size:
        return copclib.EbVlr(0)
    template = scratch / "extra_bytes.copc.laz"
    config = copclib.CopcConfigWriter(layout.point_format, copclib.Vector3(*layout.scales),
                                      copclib.Vector3(*layout.offsets), "", copclib.EbVlr(layout.extra_size))
    writer = copclib.FileWriter(str(template), config)
    header = writer.copc_config.las_header
    header.min, header.max = copclib.Vector3(0, 0, 0), copclib.Vector3(1, 1, 1)
    writer.AddNode(copclib.VoxelKey(0, 0, 0, 0), copclib.VectorChar(np.zeros(header.point_record_length, np.int8)))
    writer.Close()
    _replace_extra_bytes(template, layout.extra_bytes)
    return copclib.FileReader(str(template)).copc_config.extra_bytes_vlr


def _replace_extra_bytes(path: Path, descriptors: bytes) -> None:
    """In the LAS file ``path``: the extra-bytes VLR's descriptors replaced by ``descriptors``
    (no more bytes than it holds), the bytes freed made an unused VLR of ours, and copclib's
    extents VLR (``copc``, 10000) renamed ours too."""
    with open(path, "r+b") as file:
        head = file.read(375)
        header_size, = struct.unpack_from("<H", head, 94)
        count, = struct.unpack_from("<I", head, 100)
        position, found = header_size, None
        for _ in range(count):
            file.seek(position)
            user, record, length = struct.unpack("<2x16sHH", file.read(22))
            user = user.rstrip(b"\0")
            if user == b"copc" and record == 10000:
                file.seek(position)
                file.write(_vlr_header(length))
            if user == b"LASF_Spec" and record == 4:
                found = position, length
            position += VLR_HEADER_BYTES + length
        if found is None or found[1] < len(descriptors):
            raise InputError(path, "copclib wrote no extra-bytes VLR to describe the fields in")
        position, length = found
        freed = length - len(descriptors)
        file.seek(position + 20)
        file.write(struct.pack("<H", len(descriptors)))
        file.seek(position + VLR_HEADER_BYTES)
        file.write(descriptors)
        if freed:
            file.write(_vlr_header(freed - VLR_HEADER_BYTES) + bytes(freed - VLR_HEADER_BYTES))
            file.seek(100)
            file.write(struct.pack("<I", count + 1))


def _vlr_header(length: int) -> bytes:
    """A VLR header of ours (``GaussianFusion``, record 2: unused bytes) for ``length`` bytes of data."""
    return struct.pack("<H16sHH32s", 0, b"GaussianFusion", 2, length, b"unused")
