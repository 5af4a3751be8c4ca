"""Radiometric thermal frames (real DJI Mavic 2 Enterprise Advanced R-JPEGs) to °C, and τ."""

import csv

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.raster import read_raster_pixels, write_single_band_tiff
from gaussianfusion_core.thermal import normalised_temperature, read_thermal, read_thermal_frames
from tests.conftest import shared_data


@pytest.fixture(scope="module")
def frames_folder():
    return shared_data() / "thermal-m2ea-seq"


@pytest.fixture(scope="module")
def frames(frames_folder):
    return read_thermal_frames(sorted(frames_folder.glob("*_T.JPG")))


def test_all_33_frames_decode_to_640_by_512_celsius_in_the_expected_range(frames):
    assert len(frames) == 33
    for frame in frames:
        assert frame.celsius.shape == (512, 640) and frame.celsius.dtype == np.float32
        assert 5 < frame.celsius.min() < frame.celsius.max() < 45  # about 13–35 °C for this flight
        assert frame.camera == "DJI MAVIC2-ENTERPRISE-ADVANCED"
        assert "approximation" in frame.metadata["conversion"]
        assert len(frame.metadata["dji_measurement_params"]) == 5


def test_frame_positions_match_the_flights_gps_summary(frames, frames_folder):
    with open(frames_folder / "exif_gps_summary.csv", newline="") as handle:
        summary = {row["FileName"]: row for row in csv.DictReader(handle)}
    for frame in frames:
        row = summary[frame.path.name]
        assert frame.gps[2] == pytest.approx(float(row["AbsoluteAltitude"]))
        assert frame.metadata["RelativeAltitude"] == pytest.approx(float(row["RelativeAltitude"]))
        assert frame.metadata["GimbalYawDegree"] == pytest.approx(float(row["GimbalYawDegree"]))


def test_celsius_tiff_round_trip_keeps_the_temperatures(frames, tmp_path):
    frame = frames[0]
    path = write_single_band_tiff(frame.celsius, tmp_path / "frame_celsius.tif", {"unit": "degC"})
    again = read_thermal(path)
    np.testing.assert_array_equal(again.celsius, frame.celsius)
    values, _ = read_raster_pixels(path)
    assert values.dtype == np.float32


def test_integer_temperature_tiff_uses_the_manifest_scale(frames, tmp_path):
    centi = np.round(frames[0].celsius * 100).astype(np.int16)
    path = write_single_band_tiff(centi, tmp_path / "centi.tif")
    with pytest.raises(InputError, match="needs a scale"):
        read_thermal(path)
    np.testing.assert_allclose(read_thermal(path, scale=0.01).celsius, frames[0].celsius, atol=0.006)


def test_corrupt_thermal_frame_is_reported_with_its_name(frames_folder, tmp_path):
    data = (frames_folder / "DJI_20250117111343_0139_T.JPG").read_bytes()
    broken = tmp_path / "broken_T.JPG"
    broken.write_bytes(data[:300_000])
    with pytest.raises(InputError, match="broken_T.JPG: corrupt"):
        read_thermal(broken)


def test_a_photo_that_is_not_radiometric_is_refused():
    photo = shared_data() / "opensfm" / "lund" / "images" / "01.jpg"
    with pytest.raises(InputError, match="01.jpg: JPEG without radiometric data"):
        read_thermal(photo)


def test_a_mix_of_thermal_cameras_is_refused(frames, frames_folder, tmp_path):
    tiff = write_single_band_tiff(frames[0].celsius, tmp_path / "other_camera.tif")
    with pytest.raises(InputError, match="a mix of thermal cameras"):
        read_thermal_frames([frames_folder / "DJI_20250117111343_0139_T.JPG", tiff])


def test_tau_is_zero_to_one_by_robust_percentiles_or_min_max(frames):
    celsius = np.concatenate([frame.celsius.ravel() for frame in frames[:5]])
    robust = normalised_temperature(celsius)
    assert robust.min() == 0 and robust.max() == 1
    assert np.mean(robust == 0) == pytest.approx(0.01, abs=0.005)  # the coldest 1 % clip to 0
    minmax = normalised_temperature(celsius, "minmax")
    assert minmax[np.argmin(celsius)] == 0 and minmax[np.argmax(celsius)] == 1
