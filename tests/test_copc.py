"""A tiled product as one COPC file (``io.copc``), on the IGN fixture flight's fused tiles (60,653
real LiDAR points in 16 tiles with their orthophotos' colours): read back by laspy (its LAZ reader
and its ``CopcReader``) and copclib, against the tiles' own files and COPC 1.0's definitions."""

from __future__ import annotations

import shutil

import laspy
import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import raster_sources
from gaussianfusion_core.io.copc import NODE_GRID, write_copc
from gaussianfusion_core.io.las_tiles import load_tiled, tile_las
from gaussianfusion_core.tiled_stages import fuse_tiles
from tests.conftest import FLIGHTS
from tests.test_tiled_stages import HALO, IGN_LAZ, SIZE

IGN = FLIGHTS / "ign-77055-627760"
RECORD_ORDER = ["X", "Y", "Z", "gps_time", "intensity"]


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """The fused tiles (no halo) of the IGN flight: their folder."""
    root = tmp_path_factory.mktemp("copc")
    tile_las(IGN_LAZ, root / "tiles", SIZE, HALO, chunk_points=20_000)
    manifest = load_manifest(IGN)
    fuse_tiles(root / "tiles", root / "fused", raster_sources(manifest), crs=manifest.crs)
    return root / "fused"


def tile_records(folder):
    """Every tile's point records (laspy), one array, and the first tile's header."""
    index = load_tiled(folder)
    files = [laspy.read(folder / entry.path) for entry in index.tiles]
    return np.concatenate([las.points.array for las in files]), files[0].header


def test_the_copc_holds_every_tiles_point_record_byte_for_byte_with_its_fields_and_crs(tmp_path, fused):
    """laspy's reading of the COPC against the tiles': the same records (sorted alike), the same
    fields with the same types and descriptions, scales, offsets, CRS and point counts."""
    from pyproj import CRS

    made = write_copc(fused, tmp_path / "fused.copc.laz")
    expected, header = tile_records(fused)
    copc = laspy.read(tmp_path / "fused.copc.laz")
    assert made.points == len(expected) == copc.header.point_count == 60653
    assert copc.points.array.dtype == expected.dtype
    np.testing.assert_array_equal(np.sort(copc.points.array, order=RECORD_ORDER), np.sort(expected, order=RECORD_ORDER))
    for name in header.point_format.extra_dimension_names:
        got, want = copc.point_format.dimension_by_name(name), header.point_format.dimension_by_name(name)
        assert (got.dtype, got.description) == (want.dtype, want.description), name
    np.testing.assert_array_equal(copc.header.scales, header.scales)
    np.testing.assert_array_equal(copc.header.offsets, header.offsets)
    assert CRS.from_wkt(copc.header.parse_crs().to_wkt()) == CRS.from_wkt(header.parse_crs().to_wkt())
    xyz = np.column_stack([copc.x, copc.y, copc.z])
    np.testing.assert_allclose(copc.header.mins, xyz.min(axis=0), atol=1e-9)
    np.testing.assert_allclose(copc.header.maxs, xyz.max(axis=0), atol=1e-9)
    returns = np.bincount(np.asarray(copc.return_number), minlength=16)[1:16]   # the records are the tiles'
    np.testing.assert_array_equal(copc.header.number_of_points_by_return, returns)


def test_a_bounds_query_of_laspys_copc_reader_returns_exactly_the_points_inside_the_box(tmp_path, fused):
    """laspy's ``CopcReader`` (its own reading of the COPC info and hierarchy, not copclib's)
    queried for a box crossing tile borders: exactly the tiles' records inside it."""
    write_copc(fused, tmp_path / "fused.copc.laz")
    expected, _ = tile_records(fused)
    with laspy.CopcReader.open(tmp_path / "fused.copc.laz") as reader:
        header = reader.header
        xyz = np.column_stack([expected[name] for name in ("X", "Y", "Z")]) * header.scales + header.offsets
        low = header.mins + np.array([10.0, 20.0, -1.0])
        high = low + np.array([25.0, 17.0, 1000.0])
        inside = ((xyz >= low) & (xyz <= high)).all(axis=1)
        found = reader.query(bounds=laspy.copc.Bounds(mins=low, maxs=high))
        everything = reader.query()
    assert inside.sum() > 5000 and len(everything) == len(expected)
    np.testing.assert_array_equal(np.sort(found.array, order=RECORD_ORDER),
                                  np.sort(expected[inside], order=RECORD_ORDER))


def test_each_node_holds_points_inside_its_cube_one_per_sampling_cell_above_the_leaves(tmp_path, fused):
    """copclib's reading of the hierarchy against COPC 1.0's cube (the info VLR's centre and
    half size): every node's points inside its cube; a node with children holds at most one point
    per cell of a 128³ grid over it (among the points not on a cell's face), and the root is
    sparser than the cloud."""
    import copclib

    made = write_copc(fused, tmp_path / "fused.copc.laz")
    reader = copclib.FileReader(str(tmp_path / "fused.copc.laz"))
    info = reader.copc_config.copc_info
    low = np.array([info.center_x, info.center_y, info.center_z]) - info.halfsize
    nodes = reader.GetAllNodes()
    keys = {(node.key.d, node.key.x, node.key.y, node.key.z) for node in nodes}
    assert len(nodes) == made.nodes and sum(node.point_count for node in nodes) == made.points
    assert made.spacing == pytest.approx(2 * info.halfsize / NODE_GRID)
    with laspy.open(tmp_path / "fused.copc.laz") as file:
        scales, offsets = file.header.scales, file.header.offsets
    for node in nodes:
        key = np.array([node.key.d, node.key.x, node.key.y, node.key.z])
        edge = 2 * info.halfsize / 2 ** key[0]
        record_length = reader.copc_config.las_header.point_record_length
        points = np.frombuffer(bytes(reader.GetPointData(node)), dtype=np.uint8).reshape(-1, record_length)
        xyz = points[:, :12].copy().view(np.int32) * scales + offsets
        assert len(points) == node.point_count > 0
        cube_low = low + key[1:] * edge
        assert ((xyz >= cube_low - 1e-6) & (xyz <= cube_low + edge + 1e-6)).all(), key
        has_children = any((key[0] + 1, 2 * key[1] + dx, 2 * key[2] + dy, 2 * key[3] + dz) in keys
                           for dx in (0, 1) for dy in (0, 1) for dz in (0, 1))
        if has_children:   # one point per cell, but where a point lies on a cell's face (up to rounding)
            place = (xyz - cube_low) / (edge / NODE_GRID)
            clear = (np.floor(place - 1e-6) == np.floor(place + 1e-6)).all(axis=1)
            cells = np.floor(place[clear]).astype(np.int64)
            assert clear.mean() > 0.9 and len(np.unique(cells, axis=0)) == len(cells), key
    root = [node for node in nodes if node.key.d == 0][0]
    assert 0 < root.point_count < made.points / 2


def test_the_copc_is_the_same_file_from_the_same_tiles_here_and_on_tile_workers(tmp_path, fused):
    """Two writes, one in this process and one with each tile's nodes made in a worker process
    (spawned, as Dask's are), give the same bytes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    write_copc(fused, tmp_path / "here.copc.laz")
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as executor:
        write_copc(fused, tmp_path / "workers.copc.laz", executor=executor)
    assert (tmp_path / "here.copc.laz").read_bytes() == (tmp_path / "workers.copc.laz").read_bytes()


def test_scaled_signed_and_unsigned_fields_keep_their_types_scales_and_ranges_over_all_tiles(tmp_path, fused):
    """Fields written by laspy with a scale and an offset (int16), signed (int32) and unsigned
    (uint16) read back from the COPC as the tiles give them; each field's range in its descriptor
    (laspy's parsing) spans the tiles' (the lowest minimum, the highest maximum)."""
    index = load_tiled(fused)
    folder = tmp_path / "fields"
    shutil.copytree(fused, folder)
    rng = np.random.default_rng(7)
    for entry in index.tiles:
        las = laspy.read(folder / entry.path)
        las.add_extra_dims([laspy.ExtraBytesParams("height_above", "i2", scales=[0.01], offsets=[5.0]),
                            laspy.ExtraBytesParams("label", "i4"), laspy.ExtraBytesParams("count", "u2")])
        las.height_above = rng.uniform(-200, 200, len(las.points)).round(2)
        las.label = rng.integers(-1, 9, len(las.points))
        las["count"] = rng.integers(0, 60000, len(las.points))
        las.write(folder / entry.path)
    write_copc(folder, tmp_path / "fields.copc.laz")
    expected, header = tile_records(folder)
    copc = laspy.read(tmp_path / "fields.copc.laz")
    np.testing.assert_array_equal(np.sort(copc.points.array, order=RECORD_ORDER), np.sort(expected, order=RECORD_ORDER))
    scaled = copc.point_format.dimension_by_name("height_above")
    assert scaled.scales[0] == 0.01 and scaled.offsets[0] == 5.0
    tiles = [ranges(laspy.open(folder / entry.path).header) for entry in index.tiles]
    assert {"label", "count", "height_above"} <= set(ranges(copc.header))
    for name, (low, high) in ranges(copc.header).items():
        assert low == min(tile[name][0] for tile in tiles) and high == max(tile[name][1] for tile in tiles), name


def test_a_tile_whose_colour_is_all_known_keeps_the_known_flag_so_a_products_tiles_share_one_layout(tmp_path,
                                                                                                        fused):
    """``write_laz_tile``: a fused tile (all its colour known: the IGN orthophotos cover it) and the
    same tile with its first 100 points' colour unknown (NaN, as where an orthophoto ends) both
    carry ``colour_known`` (all 1 in the first), so they have the same fields and make one COPC;
    ``read_las`` gives the colours back as they were (the flag dropped)."""
    from gaussianfusion_core.io import read_las
    from gaussianfusion_core.io.las_tiles import read_tile
    from gaussianfusion_core.tiled_stages import write_laz_tile

    index = load_tiled(fused)
    cloud, _, numbers = read_tile(fused, index, index.tiles[0].tile)
    assert np.isfinite(cloud.attrs["red"]).all()
    unknown = {name: np.where(np.arange(len(cloud)) < 100, np.nan, cloud.attrs[name]).astype(np.float32)
               for name in ("red", "green", "blue")}
    write_laz_tile(cloud, numbers, tmp_path, 0, "known_0.laz")
    write_laz_tile(cloud.with_attrs(**unknown), numbers, tmp_path, 1, "part_1.laz")
    headers = [laspy.open(tmp_path / name).header for name in ("known_0.laz", "part_1.laz")]
    assert list(headers[0].point_format.extra_dimension_names) == list(headers[1].point_format.extra_dimension_names)
    assert "colour_known" in headers[0].point_format.extra_dimension_names
    assert (laspy.read(tmp_path / "known_0.laz")["colour_known"] == 1).all()
    np.testing.assert_array_equal(laspy.read(tmp_path / "part_1.laz")["colour_known"], np.arange(len(cloud)) >= 100)
    again = read_las(tmp_path / "known_0.laz", origin=cloud.origin)
    assert "colour_known" not in again.attrs
    np.testing.assert_array_equal(again.attrs["red"], cloud.attrs["red"])


def ranges(header):
    """Each extra field's (minimum, maximum) as the header's extra-bytes VLR records them (laspy)."""
    extra = [vlr for vlr in header.vlrs if isinstance(vlr, laspy.vlrs.known.ExtraBytesVlr)][0]
    return {record.name.rstrip(b"\0").decode(): (record.min[0], record.max[0]) for record in extra.extra_bytes_structs
            if record.min_is_relevant() and record.max_is_relevant()}


def test_tiles_of_different_scales_are_refused_in_one_line_naming_the_tile_and_leave_the_earlier_file(tmp_path,
                                                                                                        fused):
    """A tile whose scales differ from the first's fails the write, naming it; a COPC written
    before stays whole."""
    write_copc(fused, tmp_path / "fused.copc.laz")
    before = (tmp_path / "fused.copc.laz").read_bytes()
    folder = tmp_path / "mixed"
    shutil.copytree(fused, folder)
    last = load_tiled(folder).tiles[-1].path
    las = laspy.read(folder / last)
    las.change_scaling(scales=[0.001] * 3)
    las.write(folder / last)
    with pytest.raises(InputError, match=rf"{last}: its point format, scales, offsets or fields differ from the first "
                                         r"tile's \(fused_\d+\.laz\): COPC holds one layout"):
        write_copc(folder, tmp_path / "fused.copc.laz")
    assert (tmp_path / "fused.copc.laz").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["fused.copc.laz", "mixed"]   # no scratch left
