"""A LAS/LAZ file cut into tiles with halos while it streams (``io.las_tiles``), on the real IGN
tiles: each tile file holds exactly the source's points inside the tile grown by its halo, as the
same point records, and reads back with the whole file's coordinates and colours."""

import json

import laspy
import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.io.las_tiles import TILE_VLR_USER_ID, load_tiled, read_tile, tile_las
from tests.conftest import IGN_LAZ, IGN_TILES

SIZE, HALO = 20.0, 3.0


@pytest.fixture(scope="module")
def tiled(tmp_path_factory):
    """The IGN flight's tile cut into 20 m tiles with 3 m halos, read 7,000 points at a time (so
    the file streams through in 9 chunks)."""
    folder = tmp_path_factory.mktemp("tiled") / "tiles"
    return folder, tile_las(IGN_LAZ, folder, SIZE, HALO, chunk_points=7000)


def in_grown_bounds(xyz: np.ndarray, bounds, halo: float) -> np.ndarray:
    """Which points lie in the rectangle ``bounds`` grown by ``halo`` on every side (the halo's
    definition)."""
    xmin, ymin, xmax, ymax = bounds
    return ((xyz[:, 0] >= xmin - halo) & (xyz[:, 0] <= xmax + halo)
            & (xyz[:, 1] >= ymin - halo) & (xyz[:, 1] <= ymax + halo))


def test_each_tile_file_holds_the_source_points_of_its_tile_and_halo_with_identical_coordinates_and_attributes(tiled):
    folder, index = tiled
    whole = read_cloud(IGN_LAZ)
    assert index.points == len(whole) and index == load_tiled(folder)
    assert index.low == tuple(whole.xyz.min(axis=0)) and index.high == tuple(whole.xyz.max(axis=0))
    np.testing.assert_allclose(index.mean, whole.xyz.mean(axis=0), rtol=1e-12)   # summed chunk by chunk
    assert sum(entry.interior for entry in index.tiles) == len(whole)   # every point in exactly one tile
    for entry in index.tiles:
        cloud, interior, numbers = read_tile(folder, index, entry.tile)
        expected = np.flatnonzero(in_grown_bounds(whole.xyz, index.grid.bounds(entry.tile), HALO))
        assert len(cloud) == entry.points == len(expected)
        np.testing.assert_array_equal(numbers, expected)   # each point's number in the source
        np.testing.assert_array_equal(cloud.origin, whole.origin)
        np.testing.assert_array_equal(cloud.xyz, whole.xyz[expected])
        assert set(cloud.attrs) == set(whole.attrs)
        for name, values in whole.attrs.items():
            np.testing.assert_array_equal(cloud.attrs[name], values[expected], err_msg=name)
        own = in_grown_bounds(cloud.xyz, index.grid.bounds(entry.tile), 0.0)
        edge = ((cloud.xyz[:, 0] == index.grid.bounds(entry.tile)[2]) | (cloud.xyz[:, 1] == index.grid.bounds(entry.tile)[3]))
        np.testing.assert_array_equal(interior, own & ~edge)   # a point on the upper / right edge: the next tile's
        assert interior.sum() == entry.interior


def test_tile_files_copy_the_source_point_records_and_name_their_tile_and_halo(tiled):
    """The integer records of every dimension, the scales and offsets, and the source's VLRs are
    the source's; a VLR of ours records the tile, its bounds and the halo."""
    folder, index = tiled
    source = laspy.read(IGN_LAZ)
    xy = np.column_stack([source.x, source.y]) - np.array(index.origin[:2])
    entry = max(index.tiles, key=lambda entry: entry.points)
    tile = laspy.read(folder / entry.path)
    inside = np.flatnonzero(in_grown_bounds(xy, index.grid.bounds(entry.tile), HALO))
    assert tile.header.point_format.id == source.header.point_format.id
    np.testing.assert_array_equal(tile.header.scales, source.header.scales)
    np.testing.assert_array_equal(tile.header.offsets, source.header.offsets)
    assert tile.points.array.tobytes() == source.points.array[inside].tobytes()
    ours = [vlr for vlr in tile.header.vlrs if vlr.user_id == TILE_VLR_USER_ID]
    assert len(ours) == 1 and json.loads(ours[0].record_data) == {
        "tile": entry.tile, "bounds": list(index.grid.bounds(entry.tile)), "halo": HALO}
    assert [(v.user_id, v.record_id) for v in tile.header.vlrs if v.user_id != TILE_VLR_USER_ID] == \
        [(v.user_id, v.record_id) for v in source.header.vlrs]


def test_a_file_larger_than_one_chunk_tiles_as_it_does_in_one_chunk(tmp_path, tiled):
    folder, index = tiled
    one_chunk = tile_las(IGN_LAZ, tmp_path / "one", SIZE, HALO, chunk_points=10**7)
    assert one_chunk.tiles == index.tiles
    for entry in index.tiles:
        assert laspy.read(folder / entry.path).points.array.tobytes() == \
            laspy.read(tmp_path / "one" / entry.path).points.array.tobytes()


def test_a_corrupt_file_fails_in_one_line_and_leaves_the_earlier_tiles_intact(tmp_path):
    folder = tmp_path / "tiles"
    tile_las(IGN_TILES[0], folder, SIZE, HALO)
    before = {path.name: path.read_bytes() for path in folder.iterdir()}
    truncated = tmp_path / "truncated.laz"
    truncated.write_bytes(IGN_LAZ.read_bytes()[:150_000])
    with pytest.raises(InputError) as error:
        tile_las(truncated, folder, SIZE, HALO, chunk_points=7000)
    assert str(truncated) in str(error.value) and "\n" not in str(error.value)
    assert {path.name: path.read_bytes() for path in folder.iterdir()} == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["tiles", "truncated.laz"]   # no staging left


def test_the_tile_command_writes_the_tiles_and_their_index_and_refuses_a_bad_size_in_one_line(tmp_path, capsys):
    from gaussianfusion_assets.cli import main

    assert main(["tile", str(IGN_LAZ), "-o", str(tmp_path / "tiles"), "--size", "25", "--halo", "2", "--json"]) == 0
    index = json.loads(capsys.readouterr().out)
    assert index["points"] == len(read_cloud(IGN_LAZ)) and index["grid"]["size"] == 25 and index["grid"]["halo"] == 2
    assert sorted(path.name for path in (tmp_path / "tiles").iterdir()) == sorted(
        ["tiles.json", *(tile["path"] for tile in index["tiles"]),
         *(tile["path"].replace(".laz", ".points.npy") for tile in index["tiles"])])
    assert main(["tile", str(IGN_LAZ), "-o", str(tmp_path / "bad"), "--size", "0"]) == 2
    error = capsys.readouterr().err.strip()
    assert "size > 0" in error and "\n" not in error and not (tmp_path / "bad").exists()
