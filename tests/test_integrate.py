"""The fused cloud on real flights: LiDAR geometry and dimensions kept, orthophoto bands added."""

import shutil

import numpy as np
import pytest

from gaussianfusion_core.compare import compare_clouds
from gaussianfusion_core.flight import load_manifest
from gaussianfusion_core.integrate import fuse, read_sensor_clouds
from gaussianfusion_core.io import read_raster
from gaussianfusion_core.transfer import sample_raster
from gaussianfusion_core.errors import InputError
from tests.conftest import AUTZEN_FLIGHT, IGN_FLIGHT, IGN_IRC, IGN_LAZ, IGN_RGB, thermal_raster_flight


def _fused(folder):
    manifest = load_manifest(folder)
    clouds = read_sensor_clouds(manifest, manifest.params("sensor_clouds")).clouds
    return clouds, fuse(manifest, clouds, manifest.params("fused_cloud"))


def test_fused_cloud_takes_rgb_from_the_orthophoto_and_nir_from_the_irc_band():
    clouds, fused = _fused(IGN_FLIGHT)
    lidar = clouds["lidar"]
    assert np.all(lidar.attrs["red"] == 0)  # the tile's own colour fields are empty
    expected_rgb = sample_raster(lidar, read_raster(IGN_RGB), ["red", "green", "blue"])
    expected_nir = sample_raster(lidar, read_raster(IGN_IRC), ["nir", "", ""])
    np.testing.assert_allclose(fused.attrs["red"], expected_rgb.values["red"], atol=1e-7)
    np.testing.assert_allclose(fused.attrs["nir"], expected_nir.values["nir"], atol=1e-7)
    assert fused.attrs["red"].std() > 0.05
    assert (fused.attrs["source_modality"] == 0b011).all()  # lidar + rgb everywhere on this tile


def test_fused_cloud_keeps_every_lidar_point_and_dimension():
    clouds, fused = _fused(IGN_FLIGHT)
    lidar = clouds["lidar"]
    np.testing.assert_array_equal(fused.absolute_xyz, lidar.absolute_xyz)
    for name, values in lidar.attrs.items():
        if name not in ("red", "green", "blue", "nir"):
            np.testing.assert_array_equal(fused.attrs[name], values, err_msg=name)
    assert compare_clouds(fused, lidar).hausdorff == 0


def test_points_off_the_orthophoto_keep_their_own_colour_with_confidence_zero():
    clouds, fused = _fused(AUTZEN_FLIGHT)
    off = fused.attrs["confidence"] == 0
    assert 0 < off.sum() < len(fused)
    np.testing.assert_array_equal(fused.attrs["red"][off], clouds["lidar"].attrs["red"][off])
    assert (fused.attrs["source_modality"][off] == 0b001).all()


def test_single_modality_without_raster_passes_through(tmp_path):
    folder = tmp_path / "lidar-only"
    folder.mkdir()
    shutil.copy(IGN_LAZ, folder / "tile.laz")
    (folder / "flight.toml").write_text('[inputs.lidar]\ncloud = "tile.laz"\n')
    clouds, fused = _fused(folder)
    np.testing.assert_array_equal(fused.xyz, clouds["lidar"].xyz)
    assert (fused.attrs["confidence"] == 1).all()


@pytest.mark.parametrize("classes, expected", [([2], {2}), ([2, 6], {2, 6})])
def test_lidar_classes_parameter_keeps_only_those_classes(tmp_path, classes, expected):
    folder = tmp_path / "ground"
    folder.mkdir()
    shutil.copy(IGN_LAZ, folder / "tile.laz")
    (folder / "flight.toml").write_text(f'[inputs.lidar]\ncloud = "tile.laz"\n[sensor_clouds]\nlidar_classes = {classes}\n')
    clouds, _ = _fused(folder)
    assert set(np.unique(clouds["lidar"].attrs["classification"]).tolist()) == expected


def test_fused_cloud_carries_the_attribute_vector_with_unit_normals_pointing_up():
    _, fused = _fused(IGN_FLIGHT)
    assert {"red", "green", "blue", "nir", "intensity", "normal_x", "normal_y", "normal_z",
            "confidence", "source_modality"} <= set(fused.attrs)
    normals = np.column_stack([fused.attrs[f"normal_{axis}"] for axis in "xyz"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    assert (normals[:, 2] >= 0).all()


def test_thermal_orthomosaic_in_centikelvin_gives_celsius_and_tau_by_the_manifest_scale(tmp_path):
    """Derived data: real °C draped over the IGN tile (``draped_thermal_raster``)."""
    from tests.conftest import draped_thermal_raster

    folder = thermal_raster_flight(tmp_path, "scale = 0.01\noffset = -273.15\n")
    clouds, fused = _fused(folder)
    celsius = read_raster(draped_thermal_raster(tmp_path / "celsius.tif"))
    expected = sample_raster(clouds["lidar"], celsius, ["temperature"]).values["temperature"]
    np.testing.assert_allclose(fused.attrs["temperature"], expected, atol=0.006)
    assert 0 <= fused.attrs["tau"].min() and fused.attrs["tau"].max() <= 1 and fused.attrs["tau"].std() > 0.1
    assert (fused.attrs["source_modality"] == 0b101).all()


def test_integer_thermal_raster_without_a_scale_is_refused(tmp_path):
    folder = thermal_raster_flight(tmp_path, "")
    with pytest.raises(InputError, match="thermal_centikelvin.tif: integer temperature raster needs 'scale'"):
        _fused(folder)


def test_combination_uses_only_its_modalities(tmp_path):
    from gaussianfusion_core.integrate import unsupported_reason

    folder = thermal_raster_flight(tmp_path, "scale = 0.01\noffset = -273.15\n")
    manifest = load_manifest(folder)
    clouds = read_sensor_clouds(manifest, manifest.params("sensor_clouds")).clouds
    lidar_alone = fuse(manifest, clouds, manifest.params("fused_cloud"), ("lidar",))
    assert "temperature" not in lidar_alone.attrs and (lidar_alone.attrs["source_modality"] == 1).all()
    assert unsupported_reason(manifest, ("rgb", "thermal")) == "the flight has no rgb input"
    assert unsupported_reason(manifest, ("thermal",)).startswith("none of thermal brings a cloud")
    assert unsupported_reason(manifest, ("thermal", "lidar")) is None


def _tiff_frames_flight(tmp_path, scale_lines):
    """Six real M2EA frames rewritten as uint16 centi-kelvin TIFFs (as some thermal exports are)."""
    from gaussianfusion_core.io.raster import write_single_band_tiff
    from gaussianfusion_core.thermal import read_thermal
    from tests.conftest import FLIGHTS

    folder = tmp_path / "tiff-frames"
    (folder / "frames").mkdir(parents=True)
    for path in sorted((FLIGHTS / "thermal-m2ea" / "frames").glob("*.JPG"))[:6]:
        centikelvin = np.round((read_thermal(path).celsius + 273.15) * 100).astype(np.uint16)
        write_single_band_tiff(centikelvin, folder / "frames" / f"{path.stem}.tif")
    (folder / "flight.toml").write_text(f'[inputs.thermal]\nimages = "frames"\n{scale_lines}')
    return folder


def test_integer_tiff_frames_take_the_manifest_scale_into_celsius(tmp_path):
    folder = _tiff_frames_flight(tmp_path, "scale = 0.01\noffset = -273.15\n")
    manifest = load_manifest(folder)
    thermal = read_sensor_clouds(manifest, manifest.params("sensor_clouds")).clouds["thermal"]
    assert len(thermal) > 100
    assert 5 < np.nanmin(thermal.attrs["temperature"]) < np.nanmax(thermal.attrs["temperature"]) < 45
    with pytest.raises(InputError, match="needs a scale"):
        manifest = load_manifest(_tiff_frames_flight(tmp_path / "unscaled", ""))
        read_sensor_clouds(manifest, manifest.params("sensor_clouds"))


def test_an_input_without_a_crs_is_named_in_a_warning_until_the_manifest_names_the_crs(tmp_path):
    """Autzen's orthophoto (a JPEG + world file) has no CRS, its LiDAR has one: without [flight]
    crs the raster is named in one warning line; with it (EPSG:2994, which pyproj finds equal to
    the LiDAR's WKT) nothing is warned and the raster is sampled in that CRS, the same colours."""
    import re

    from gaussianfusion_core.integrate import unknown_crs_warnings

    folder = tmp_path / "autzen"
    shutil.copytree(AUTZEN_FLIGHT, folder)
    manifest_path = folder / "flight.toml"
    named = load_manifest(folder)
    assert named.crs == "EPSG:2994"
    manifest_path.write_text(re.sub(r"(?m)^crs = .*\n", "", manifest_path.read_text()))
    unnamed = load_manifest(folder)
    clouds = read_sensor_clouds(unnamed, unnamed.params("sensor_clouds")).clouds
    warnings = unknown_crs_warnings(unnamed, clouds)
    assert len(warnings) == 1 and "autzen.jpg: no CRS" in warnings[0] and "lidar cloud" in warnings[0]
    assert unknown_crs_warnings(named, read_sensor_clouds(named, named.params("sensor_clouds")).clouds) == []
    with_crs, without_crs = (fuse(m, read_sensor_clouds(m, m.params("sensor_clouds")).clouds, m.params("fused_cloud"))
                             for m in (named, unnamed))
    np.testing.assert_array_equal(with_crs.attrs["red"], without_crs.attrs["red"])
