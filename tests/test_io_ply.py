"""PLY with arbitrary vertex properties, in all three encodings, on real LiDAR points."""

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud, read_ply, write_ply
from tests.conftest import IGN_LAZ


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ).subsample(5000, seed=1)


def _write_raw_ply(path, encoding, vertices: np.ndarray):
    types = {"f8": "double", "f4": "float", "u1": "uchar", "u2": "ushort", "i4": "int"}
    header = ["ply", f"format {encoding} 1.0", f"element vertex {len(vertices)}"]
    header += [f"property {types[vertices.dtype[n].str[1:]]} {n}" for n in vertices.dtype.names]
    header += ["element face 0", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode())
        if encoding == "ascii":
            np.savetxt(handle, vertices, fmt=["%.17g" if vertices.dtype[n].kind == "f" else "%d"
                                              for n in vertices.dtype.names])
        else:
            handle.write(vertices.tobytes())


@pytest.mark.parametrize("encoding, order", [("binary_little_endian", "<"), ("binary_big_endian", ">"),
                                             ("ascii", "<")])
def test_ply_encodings_read_doubles_and_any_property(tmp_path, tile, encoding, order):
    absolute = tile.absolute_xyz
    vertices = np.empty(len(tile), dtype=[(n, order + t) for n, t in [
        ("x", "f8"), ("y", "f8"), ("z", "f8"), ("scalar_intensity", "u2"), ("label", "u1"),
        ("nx", "f4"), ("red", "u1")]])
    vertices["x"], vertices["y"], vertices["z"] = absolute.T
    vertices["scalar_intensity"] = tile.attrs["intensity"]
    vertices["label"] = tile.attrs["classification"]
    vertices["nx"] = np.linspace(-1, 1, len(tile))
    vertices["red"] = np.arange(len(tile)) % 256
    path = tmp_path / f"{encoding}.ply"
    _write_raw_ply(path, encoding, vertices)
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud.absolute_xyz, absolute)  # Lambert-93 doubles, exact
    np.testing.assert_array_equal(cloud.attrs["scalar_intensity"], tile.attrs["intensity"])
    assert cloud.attrs["scalar_intensity"].dtype == np.uint16
    np.testing.assert_array_equal(cloud.attrs["label"], tile.attrs["classification"])
    np.testing.assert_allclose(cloud.attrs["normal_x"], vertices["nx"])
    np.testing.assert_allclose(cloud.attrs["red"], vertices["red"] / 255, atol=1e-7)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_gives_the_same_properties_back(tmp_path, tile, binary):
    first = tmp_path / "first.ply"
    write_ply(tile.with_attrs(red=np.linspace(0, 1, len(tile), dtype=np.float32)), first, binary=binary)
    cloud = read_ply(first)
    second = tmp_path / "second.ply"
    write_ply(cloud, second, binary=binary)
    again = read_ply(second)
    np.testing.assert_array_equal(again.absolute_xyz, tile.absolute_xyz)
    assert set(again.attrs) == set(cloud.attrs)
    for name in cloud.attrs:
        np.testing.assert_array_equal(again.attrs[name], cloud.attrs[name], err_msg=name)
        assert again.attrs[name].dtype == cloud.attrs[name].dtype


def test_ply_without_xyz_is_reported(tmp_path):
    path = tmp_path / "no_xyz.ply"
    _write_raw_ply(path, "binary_little_endian", np.zeros(3, dtype=[("u", "<f4"), ("v", "<f4")]))
    with pytest.raises(InputError, match="no_xyz.ply: PLY vertices have no x/y/z properties"):
        read_ply(path)


def test_truncated_binary_ply_is_reported(tmp_path, tile):
    path = tmp_path / "full.ply"
    write_ply(tile, path)
    broken = tmp_path / "cut.ply"
    broken.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(InputError, match="cut.ply: truncated"):
        read_ply(broken)


def test_a_ply_header_claiming_a_billion_vertices_is_refused_before_reading(tmp_path, tile):
    """The claim is checked against the bytes the file has left, not read into memory first."""
    path = tmp_path / "claims.ply"
    write_ply(tile, path)
    data = path.read_bytes().replace(f"element vertex {len(tile)}".encode(), b"element vertex 1000000000", 1)
    path.write_bytes(data)
    with pytest.raises(InputError, match="truncated: expected 1000000000 vertices"):
        read_ply(path)
