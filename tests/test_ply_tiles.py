"""A PLY file cut into tiles with halos while it streams (``io.ply_tiles``), on the real IGN tile
written as PLY (60,653 points with their LAS attributes): each tile holds exactly the source's
vertices inside the tile grown by its halo, as the same vertex records, and reads back with the
whole file's coordinates and attributes; binary little and big endian, and ASCII."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud, read_ply, tile_cloud, write_ply
from gaussianfusion_core.io.las_tiles import load_tiled, read_tile
from gaussianfusion_core.io.ply_tiles import TILE_COMMENT, tile_ply
from tests.conftest import IGN_LAZ
from tests.test_las_tiles import in_grown_bounds

SIZE, HALO = 20.0, 3.0


def big_endian_copy(source, path) -> None:
    """``source`` (a binary little-endian PLY) rewritten as binary big endian, by hand: the same
    header but its format line, every record byte-swapped."""
    data = source.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].replace(b"binary_little_endian", b"binary_big_endian")
    names = [line.split()[2].decode() for line in header.splitlines() if line.startswith(b"property")]
    types = [line.split()[1].decode() for line in header.splitlines() if line.startswith(b"property")]
    codes = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4", "float": "f4",
             "double": "f8"}
    little = np.frombuffer(data[end:], dtype=[(name, "<" + codes[kind]) for name, kind in zip(names, types)])
    path.write_bytes(header + little.astype([(name, ">" + codes[kind]) for name, kind in zip(names, types)]).tobytes())


@pytest.fixture(scope="module", params=["binary_little_endian", "binary_big_endian", "ascii"])
def ply_file(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ply")
    write_ply(read_cloud(IGN_LAZ), folder / "little.ply", binary=request.param != "ascii")
    if request.param != "binary_big_endian":
        return folder / "little.ply"
    big_endian_copy(folder / "little.ply", folder / "big.ply")
    return folder / "big.ply"


def test_each_ply_tile_holds_the_source_vertices_of_its_tile_and_halo_with_identical_coordinates_and_attributes(
        tmp_path, ply_file):
    """Read 7,000 vertices at a time (9 chunks)."""
    whole = read_ply(ply_file)
    index = tile_ply(ply_file, tmp_path / "tiles", SIZE, HALO, chunk_points=7000)
    assert index.points == len(whole) == 60_653 and index == load_tiled(tmp_path / "tiles")
    assert index.origin == tuple(whole.origin) and len(index.tiles) == 9
    assert index.low == tuple(whole.xyz.min(axis=0)) and index.high == tuple(whole.xyz.max(axis=0))
    assert sum(entry.interior for entry in index.tiles) == len(whole)
    for entry in index.tiles:
        cloud, interior, numbers = read_tile(tmp_path / "tiles", index, entry.tile)
        expected = np.flatnonzero(in_grown_bounds(whole.xyz, index.grid.bounds(entry.tile), HALO))
        assert entry.path.endswith(".ply") and len(cloud) == entry.points == len(expected)
        np.testing.assert_array_equal(numbers, expected)
        np.testing.assert_array_equal(cloud.xyz, whole.xyz[expected])
        assert set(cloud.attrs) == set(whole.attrs) and len(whole.attrs) >= 10
        for name, values in whole.attrs.items():
            np.testing.assert_array_equal(cloud.attrs[name], values[expected], err_msg=name)
            assert cloud.attrs[name].dtype == values.dtype, name
        assert interior.sum() == entry.interior


def test_ply_tiles_copy_the_source_records_and_name_their_tile_and_halo(tmp_path, ply_file):
    """A binary source's tiles are its records byte for byte (the same header types and byte
    order); each header's comment names the tile, its bounds and the halo."""
    index = tile_cloud(ply_file, tmp_path / "tiles", SIZE, HALO)
    entry = max(index.tiles, key=lambda entry: entry.points)
    data = (tmp_path / "tiles" / entry.path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    comment = next(line for line in data[:end].decode().splitlines() if line.startswith(f"comment {TILE_COMMENT}"))
    assert json.loads(comment.removeprefix(f"comment {TILE_COMMENT} ")) == {
        "tile": entry.tile, "bounds": list(index.grid.bounds(entry.tile)), "halo": HALO}
    source = ply_file.read_bytes()
    if b"format ascii" in source[:200]:
        return
    start = source.index(b"end_header\n") + len(b"end_header\n")
    record = (len(source) - start) // index.points
    numbers = np.load(tmp_path / "tiles" / entry.numbers_path)
    rows = np.frombuffer(source[start:], dtype=np.dtype((np.void, record)))
    assert data[end:] == rows[numbers].tobytes()
    assert (b"binary_big_endian" in data[:end]) == (b"binary_big_endian" in source[:start])


def test_a_truncated_ply_fails_in_one_line_and_leaves_the_earlier_tiles(tmp_path):
    write_ply(read_cloud(IGN_LAZ), tmp_path / "cloud.ply")
    tile_ply(tmp_path / "cloud.ply", tmp_path / "tiles", SIZE, HALO)
    before = sorted(path.name for path in (tmp_path / "tiles").iterdir())
    data = (tmp_path / "cloud.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:len(data) - 1000])
    with pytest.raises(InputError, match=r"cut\.ply: truncated: expected 60653 vertices"):
        tile_ply(tmp_path / "cut.ply", tmp_path / "tiles", SIZE, HALO)
    assert sorted(path.name for path in (tmp_path / "tiles").iterdir()) == before
