"""LAS/LAZ round trips over every LAS/LAZ file of ../shared/data, and clear errors on bad files."""

import laspy
import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud, write_cloud
from tests.conftest import AUTZEN_LAS, IGN_LAZ, shared_clouds


def _assert_same_points(original: laspy.LasData, written: laspy.LasData, dimensions):
    for name in dimensions:
        np.testing.assert_array_equal(np.asarray(original[name]), np.asarray(written[name]), err_msg=name)


@pytest.mark.parametrize("path", shared_clouds(), ids=lambda p: p.name)
def test_las_round_trip_preserves_coordinates_dimensions_and_crs(path, tmp_path):
    out = tmp_path / f"round_trip{path.suffix}"
    write_cloud(read_cloud(path), out)
    original, written = laspy.read(path), laspy.read(out)
    assert str(written.header.version) == str(original.header.version)
    assert written.header.point_format.id == original.header.point_format.id
    np.testing.assert_array_equal(written.header.scales, original.header.scales)
    np.testing.assert_array_equal(written.header.offsets, original.header.offsets)
    _assert_same_points(original, written, original.point_format.dimension_names)  # X, Y, Z included
    assert written.header.parse_crs() == original.header.parse_crs()


def test_extra_bytes_survive_round_trip_with_types_and_scales(tmp_path):
    las = laspy.read(IGN_LAZ)
    rng = np.random.default_rng(3)
    las.add_extra_dims([
        laspy.ExtraBytesParams("height_above_ground", "float64", "metres"),
        laspy.ExtraBytesParams("label", "uint8"),
        laspy.ExtraBytesParams("temperature", "int16", "°C", scales=np.array([0.01]), offsets=np.array([0.0])),
    ])
    las.height_above_ground = las.z - las.z.min()
    las.label = las.classification
    las.temperature = np.round(rng.uniform(-5, 40, len(las.points)), 2)
    source = tmp_path / "with_extra_bytes.laz"
    las.write(source)
    out = tmp_path / "round_trip.laz"
    cloud = read_cloud(source)
    assert cloud.attrs["height_above_ground"].dtype == np.float64
    write_cloud(cloud, out)
    original, written = laspy.read(source), laspy.read(out)
    assert list(written.point_format.extra_dimension_names) == list(original.point_format.extra_dimension_names)
    _assert_same_points(original, written, original.point_format.dimension_names)
    info = written.header.point_format.dimension_by_name("temperature")
    assert info.dtype == np.int16 and np.allclose(info.scales, 0.01)


def test_legacy_las12_becomes_las14_product_without_losing_points_or_crs(tmp_path):
    out = tmp_path / "autzen14.laz"
    write_cloud(read_cloud(AUTZEN_LAS), out, las14=True)
    original, written = laspy.read(AUTZEN_LAS), laspy.read(out)
    assert str(written.header.version) == "1.4" and written.header.point_format.id == 7
    _assert_same_points(original, written, ["X", "Y", "Z", "intensity", "classification", "red", "green",
                                            "blue", "gps_time", "return_number", "point_source_id"])
    np.testing.assert_allclose(written.scan_angle * 0.006, original.scan_angle_rank, atol=0.003)
    assert written.header.parse_crs().equals(original.header.parse_crs())


def test_colours_are_float_zero_to_one_with_the_files_depth_remembered():
    autzen = read_cloud(AUTZEN_LAS)  # 8-bit colours in 16-bit fields
    raw = laspy.read(AUTZEN_LAS)
    assert autzen.meta["las"]["colour_depth"] == 8
    np.testing.assert_allclose(autzen.attrs["red"], raw.red / 255, atol=1e-6)


def test_truncated_las_is_reported_with_its_path(tmp_path):
    data = AUTZEN_LAS.read_bytes()
    broken = tmp_path / "truncated.las"
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated.las: truncated: the header declares 110000 points"):
        read_cloud(broken)


def test_truncated_laz_is_reported_with_its_path(tmp_path):
    broken = tmp_path / "truncated.laz"
    broken.write_bytes(IGN_LAZ.read_bytes()[:100_000])
    with pytest.raises(InputError, match="truncated.laz: truncated or corrupt compressed points"):
        read_cloud(broken)


BIT_FIELDS = {"return_number", "number_of_returns", "classification", "scanner_channel", "synthetic",
              "key_point", "withheld", "overlap", "scan_direction_flag", "edge_of_flight_line"}
LAS_VERSION_OF_FORMAT = {0: "1.2", 1: "1.2", 2: "1.2", 3: "1.2", 4: "1.3", 5: "1.3",
                         6: "1.4", 7: "1.4", 8: "1.4", 9: "1.4", 10: "1.4"}


@pytest.mark.parametrize("point_format", range(11))
def test_every_point_format_round_trips_as_las_and_laz(tmp_path, point_format):
    real = laspy.read(IGN_LAZ)
    converted = laspy.convert(real, point_format_id=point_format,
                              file_version=LAS_VERSION_OF_FORMAT[point_format])
    rng = np.random.default_rng(point_format)
    for name in converted.point_format.dimension_names:  # fields the IGN tile leaves at zero get values
        values = np.asarray(converted[name])
        if name not in BIT_FIELDS | {"X", "Y", "Z"} and values.dtype.kind == "u" and not values.any():
            converted[name] = rng.integers(0, np.iinfo(values.dtype).max, len(values), dtype=values.dtype)
    for suffix in (".las", ".laz"):
        source, out = tmp_path / f"format{point_format}{suffix}", tmp_path / f"out{point_format}{suffix}"
        converted.write(source)
        write_cloud(read_cloud(source), out)
        original, written = laspy.read(source), laspy.read(out)
        assert written.header.point_format.id == point_format
        assert str(written.header.version) == LAS_VERSION_OF_FORMAT[point_format]
        _assert_same_points(original, written, original.point_format.dimension_names)
        assert written.header.parse_crs() == original.header.parse_crs()


def test_laz_that_is_not_laz_is_reported(tmp_path):
    fake = tmp_path / "not_really.laz"
    fake.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputError, match="not_really.laz: not a readable LAS/LAZ file"):
        read_cloud(fake)


def test_missing_cloud_file_is_reported(tmp_path):
    with pytest.raises(InputError, match="absent.laz: file not found"):
        read_cloud(tmp_path / "absent.laz")


@pytest.mark.parametrize("point_format, with_rgb", [(0, 2), (1, 3), (6, 7)])
def test_colour_given_to_a_format_without_rgb_moves_it_to_the_matching_format_with_16_bit_colour(
        tmp_path, point_format, with_rgb):
    """The IGN tile converted to a format without RGB, then coloured (the orthophoto's kind of
    values, here seeded): the product is the matching format with RGB, every field of the source
    kept, the colour in the RGB fields at 16 bits — not float extra bytes CloudCompare ignores."""
    source = tmp_path / f"format{point_format}.laz"
    laspy.convert(laspy.read(IGN_LAZ), point_format_id=point_format,
                  file_version=LAS_VERSION_OF_FORMAT[point_format]).write(source)
    cloud = read_cloud(source)
    colour = np.random.default_rng(point_format).uniform(0, 1, (len(cloud), 3)).astype(np.float32)
    write_cloud(cloud.with_attrs(red=colour[:, 0], green=colour[:, 1], blue=colour[:, 2]), tmp_path / "out.laz")
    original, written = laspy.read(source), laspy.read(tmp_path / "out.laz")
    assert written.header.point_format.id == with_rgb and not list(written.point_format.extra_dimension_names)
    assert str(written.header.version) == LAS_VERSION_OF_FORMAT[with_rgb]
    _assert_same_points(original, written, original.point_format.dimension_names)
    for axis, name in enumerate(("red", "green", "blue")):
        np.testing.assert_array_equal(np.asarray(written[name]), np.round(colour[:, axis] * 65535).astype(np.uint16))


def test_unknown_colour_is_zero_with_a_colour_known_flag_and_reads_back_as_nan(tmp_path):
    """Points whose colour is unknown (NaN) cannot be NaN in integer fields: LAS and PLY carry
    colour_known = 0 for them (1 elsewhere), and reading gives NaN back, never black."""
    from gaussianfusion_core.io import read_ply, write_ply

    cloud = read_cloud(AUTZEN_LAS)
    unknown = np.zeros(len(cloud), dtype=bool)
    unknown[::3] = True
    colours = {name: np.where(unknown, np.nan, cloud.attrs[name]).astype(np.float32) for name in ("red", "green", "blue")}
    coloured = cloud.with_attrs(**colours)
    write_cloud(coloured, tmp_path / "out.laz")
    write_ply(coloured, tmp_path / "out.ply")
    raw = laspy.read(tmp_path / "out.laz")
    np.testing.assert_array_equal(np.asarray(raw.colour_known), (~unknown).astype(np.uint8))
    assert not np.asarray(raw.red)[unknown].any()
    for back in (read_cloud(tmp_path / "out.laz"), read_ply(tmp_path / "out.ply")):
        assert "colour_known" not in back.attrs
        for name in ("red", "green", "blue"):
            assert np.isnan(back.attrs[name][unknown]).all()
            np.testing.assert_allclose(back.attrs[name][~unknown], cloud.attrs[name][~unknown], atol=1 / 255)
    ply_header = (tmp_path / "out.ply").read_bytes().split(b"end_header")[0]
    assert b"property uchar scalar_colour_known" in ply_header  # a scalar field in CloudCompare


@pytest.mark.parametrize("field, value, problem", [
    ("points", 10 ** 9, "the header declares 1000000000 points, more than 100× compression"),
    ("vlrs", 10 ** 9, "the header declares 1000000000 VLRs, which do not fit"),
])
def test_a_header_claiming_far_more_than_the_file_holds_is_refused_at_once(tmp_path, field, value, problem):
    """A real 300-point LAZ whose header claims 10⁹ points (or VLRs) is refused from its size
    before anything is allocated by the claim (laspy would allocate 10⁹ records, 34 GB)."""
    from tests.fuzz_cases import _las_seed

    data = bytearray(_las_seed(compress=True))
    offset = {"points": 107, "vlrs": 100}[field]
    data[offset:offset + 4] = value.to_bytes(4, "little")
    path = tmp_path / "claims.laz"
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match=problem):
        read_cloud(path)


def test_a_written_product_gets_the_mode_of_any_file_the_user_writes_not_a_private_temporary_one(tmp_path):
    """The temporary file is private (mkstemp: 0o600); the product takes the umask's mode, so a
    shared products root stays readable by the group."""
    import os

    mask = os.umask(0o022)
    os.umask(mask)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    written = write_cloud(read_cloud(IGN_LAZ).subsample(100, seed=0), tmp_path / "product.laz")
    assert oct(written.stat().st_mode & 0o777) == oct(plain.stat().st_mode & 0o777) == oct(0o666 & ~mask)
