"""PLY with arbitrary vertex properties, in all three encodings, on real LiDAR points; the
per-point fields as CloudCompare's scalar fields (Debian's CloudCompare, run offscreen)."""

import os
import shutil
import subprocess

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
    np.testing.assert_array_equal(cloud.attrs["intensity"], tile.attrs["intensity"])  # scalar_ taken off
    assert cloud.attrs["intensity"].dtype == np.uint16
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


def _header(path) -> list[str]:
    return path.read_bytes().split(b"end_header")[0].decode("ascii").splitlines()


def _fields_cloud(tile):
    """The tile with the per-point fields our products carry."""
    n = len(tile)
    return tile.with_attrs(
        cluster=(np.arange(n) % 7 - 1).astype(np.int32), residual=np.linspace(-0.2, 0.3, n).astype(np.float32),
        temperature=np.linspace(8.5, 31.25, n).astype(np.float32), tau=np.linspace(0, 1, n).astype(np.float32),
        confidence=np.linspace(1, 0, n).astype(np.float32), red=np.linspace(0, 1, n).astype(np.float32))


def test_per_point_fields_are_written_as_scalar_properties_and_read_back_under_their_names(tmp_path, tile):
    path = write_ply(_fields_cloud(tile), tmp_path / "fields.ply")
    properties = {line.split()[-1] for line in _header(path) if line.startswith("property")}
    assert {"x", "y", "z", "red", "scalar_cluster", "scalar_classification", "scalar_residual",
            "scalar_temperature", "scalar_tau", "scalar_confidence"} <= properties
    assert not properties & {"cluster", "classification", "residual", "temperature"}
    cloud = read_ply(path)
    for name in ("cluster", "classification", "residual", "temperature", "tau", "confidence"):
        np.testing.assert_array_equal(cloud.attrs[name], _fields_cloud(tile).attrs[name], err_msg=name)


CLOUDCOMPARE = shutil.which("CloudCompare") or shutil.which("cloudcompare")


def _cloudcompare(*args, cwd):
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "XDG_RUNTIME_DIR": str(cwd)}
    subprocess.run([CLOUDCOMPARE, "-SILENT", *args], cwd=cwd, env=env, check=True, timeout=120,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.mark.skipif(CLOUDCOMPARE is None, reason="Debian's cloudcompare is not installed (.ci/run installs it)")
def test_cloudcompare_loads_every_per_point_field_as_a_scalar_field(tmp_path, tile):
    """CloudCompare 2.11 opens our PLY with no dialog (-SILENT) and exports ASC with a header:
    every field is a column under its own name, with our values; the coordinates come back exact
    (to the export's 6 decimals) through the global shift CloudCompare applies to large ones."""
    cloud = _fields_cloud(tile)
    write_ply(cloud, tmp_path / "fields.ply")
    _cloudcompare("-O", "-GLOBAL_SHIFT", "AUTO", "fields.ply", "-C_EXPORT_FMT", "ASC", "-ADD_HEADER",
                  "-PREC", "6", "-SAVE_CLOUDS", "FILE", "exported.asc", cwd=tmp_path)
    exported = tmp_path / "exported.asc"
    columns = exported.read_text().splitlines()[0].lstrip("/").split()
    table = np.loadtxt(exported, comments="//")
    assert columns[:3] == ["X", "Y", "Z"]
    np.testing.assert_allclose(table[:, :3], cloud.absolute_xyz, rtol=0, atol=1e-5)
    for name in ("cluster", "classification", "residual", "temperature", "tau", "confidence", "intensity"):
        assert name in columns, f"CloudCompare dropped {name} (columns: {columns})"
        np.testing.assert_allclose(table[:, columns.index(name)], cloud.attrs[name], rtol=0, atol=2e-6,
                                   err_msg=name)


@pytest.mark.skipif(CLOUDCOMPARE is None, reason="Debian's cloudcompare is not installed (.ci/run installs it)")
def test_a_ply_cloudcompare_writes_reads_back_with_its_scalar_fields_under_their_names(tmp_path, tile):
    cloud = _fields_cloud(tile)
    write_ply(cloud, tmp_path / "fields.ply")
    _cloudcompare("-O", "-GLOBAL_SHIFT", "AUTO", "fields.ply", "-C_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT",
                  "BINARY_LE", "-SAVE_CLOUDS", "FILE", "from_cloudcompare.ply", cwd=tmp_path)
    back = read_ply(tmp_path / "from_cloudcompare.ply")
    assert any(line.endswith("scalar_cluster") for line in _header(tmp_path / "from_cloudcompare.ply"))
    # CloudCompare holds coordinates as float32 after its shift: a few micrometres here.
    np.testing.assert_allclose(back.absolute_xyz, cloud.absolute_xyz, rtol=0, atol=1e-5)
    for name in ("cluster", "temperature", "tau", "confidence"):
        np.testing.assert_allclose(back.attrs[name], cloud.attrs[name], rtol=0, atol=1e-6, err_msg=name)
