"""Radiometric thermal frames to °C (real DJI Mavic 2 Enterprise Advanced R-JPEGs against DJI Thermal SDK's
own temperatures, real FLIR frames), measurement parameters, poses, and τ."""

import csv

import numpy as np
import pytest

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io.raster import read_raster_pixels, write_single_band_tiff
from gaussianfusion_core.thermal import (
    FlirRadiometry,
    TauScale,
    is_radiometric,
    normalised_temperature,
    read_thermal,
    read_thermal_frames,
)
from tests.conftest import FIXTURES, shared_data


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
        assert -5 < np.nanmin(frame.celsius) < np.nanmax(frame.celsius) < 50  # DJI SDK: about 0–42 °C here
        assert frame.camera == "DJI MAVIC2-ENTERPRISE-ADVANCED"
        assert frame.metadata["backend"] == "dji_thermal_cli" and not frame.metadata["approximate"]
        assert frame.counts.shape == (512, 640) and frame.counts.dtype == np.uint16


def test_frame_positions_match_the_flights_gps_summary(frames, frames_folder):
    with open(frames_folder / "exif_gps_summary.csv", newline="") as handle:
        summary = {row["FileName"]: row for row in csv.DictReader(handle)}
    for frame in frames:
        row = summary[frame.path.name]
        assert frame.pose.absolute_altitude == pytest.approx(float(row["AbsoluteAltitude"]))
        assert frame.pose.relative_altitude == pytest.approx(float(row["RelativeAltitude"]))
        assert frame.pose.gimbal_yaw == pytest.approx(float(row["GimbalYawDegree"]))
        assert frame.pose.altitude("relative", 10.0) == pytest.approx(float(row["RelativeAltitude"]) + 10.0)
        assert frame.pose.position_source == "DJI XMP"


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


def test_the_frames_reader_decodes_a_frame_when_asked_and_refuses_a_second_camera_then(frames, frames_folder, tmp_path):
    """``frames.image_reader`` of a radiometric folder: each frame's °C as ``read_thermal`` gives
    them, decoded when its name is asked for; a frame of another camera is refused when it is read."""
    import shutil

    from gaussianfusion_core.splat.frames import image_reader

    first = frames_folder / "DJI_20250117111343_0139_T.JPG"
    shutil.copy(first, tmp_path / first.name)
    write_single_band_tiff(frames[0].celsius, tmp_path / "other_camera.tif")
    kind, celsius = image_reader(tmp_path)
    assert kind == "thermal"
    np.testing.assert_array_equal(celsius(first.name), read_thermal(first).celsius)
    with pytest.raises(InputError, match="a mix of thermal cameras"):
        celsius("other_camera.tif")


def test_tau_is_zero_to_one_by_robust_percentiles_or_min_max(frames):
    celsius = np.concatenate([frame.celsius.ravel() for frame in frames[:5]])
    robust = normalised_temperature(celsius)
    assert robust.min() == 0 and robust.max() == 1
    assert np.mean(robust == 0) == pytest.approx(0.01, abs=0.005)  # the coldest 1 % clip to 0
    minmax = normalised_temperature(celsius, TauScale("minmax"))
    assert minmax[np.argmin(celsius)] == 0 and minmax[np.argmax(celsius)] == 1


# --- FLIR: real frames from flirpy's test data (fixtures/thermal-flir/PROVENANCE.md) ---------------

FLIR = FIXTURES / "thermal-flir"


def exiftool_reference() -> dict[str, str]:
    lines = (FLIR / "duo-pro-r.exiftool.txt").read_text().splitlines()
    return {key.strip(): value.strip() for key, value in (line.split(":", 1) for line in lines)}


def flir_jpeg(fff: bytes, path, drop: int | None = None, exif=None, xmp: bytes = b""):
    """Wrap FFF data in a JPEG's APP1 ``FLIR`` segments, as FLIR cameras write radiometric JPEGs
    (with ``exif`` and an XMP packet ``xmp`` when given, as DJI's Zenmuse XT/XT2 add them)."""
    import io
    import struct

    from PIL import Image

    preview = io.BytesIO()
    Image.new("L", (64, 48), 128).save(preview, "JPEG", **({"exif": exif} if exif is not None else {}))
    jpeg = preview.getvalue()
    if xmp:
        packet = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
        jpeg = jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(packet) + 2) + packet + jpeg[2:]
    chunks = [fff[start:start + 65000] for start in range(0, len(fff), 65000)]
    segments = b"".join(b"\xff\xe1" + struct.pack(">H", len(chunk) + 10) + b"FLIR\x00\x01"
                        + bytes([number, len(chunks) - 1]) + chunk
                        for number, chunk in enumerate(chunks) if number != drop)
    path.write_bytes(jpeg[:2] + segments + jpeg[2:])
    return path


def test_flir_fff_frame_gives_exiftools_calibration_gps_and_a_plausible_scene():
    frame = read_thermal(FLIR / "duo-pro-r.fff")
    reference = exiftool_reference()
    assert frame.camera == "FLIR " + reference["Camera Model"]
    calibration = frame.metadata["calibration"]
    assert calibration["planck_r1"] == float(reference["Planck R1"])
    assert calibration["planck_b"] == float(reference["Planck B"])
    assert calibration["planck_o"] == float(reference["Planck O"])
    assert calibration["planck_r2"] == float(reference["Planck R2"])
    assert frame.metadata["embedded"]["emissivity"] == pytest.approx(float(reference["Emissivity"]), abs=1e-4)
    assert frame.metadata["measurement"]["distance"] == pytest.approx(50.0)
    latitude, longitude, altitude = frame.pose.latitude, frame.pose.longitude, frame.pose.absolute_altitude
    assert latitude == pytest.approx(53 + 26 / 60 + 56.06 / 3600, abs=1e-5)
    assert longitude == pytest.approx(-(2 + 48 / 60 + 54.09 / 3600), abs=1e-5)
    assert altitude == pytest.approx(float(reference["GPS Altitude"].split()[0]), abs=0.01)
    assert frame.celsius.shape == (512, 640)
    assert 0 < frame.celsius.min() < frame.celsius.max() < 25  # a November morning in England


def test_flir_conversion_inverts_plancks_law_and_corrects_for_emissivity():
    from dataclasses import replace

    frame = read_thermal(FLIR / "duo-pro-r.fff")
    constants = {k: frame.metadata["calibration"][k] for k in ("planck_r1", "planck_r2", "planck_b", "planck_f", "planck_o")}
    blackbody = FlirRadiometry(**constants)  # emissivity 1, no air, no window: Planck alone
    kelvin = np.array([[263.15, 283.15], [303.15, 353.15]])
    np.testing.assert_allclose(blackbody.celsius(blackbody.counts(kelvin)), kelvin - 273.15, atol=1e-4)
    # A grey body warmer than its surroundings reads warmer once its emissivity is accounted for.
    grey = replace(blackbody, emissivity=0.9, reflected_temperature=273.15)
    counts = blackbody.counts(np.array([[293.15]]))
    assert grey.celsius(counts)[0, 0] > blackbody.celsius(counts)[0, 0]


def test_flir_counts_outside_the_planck_range_are_counted_and_a_mostly_unusable_frame_is_refused():
    """The real T420 frame under measurement parameters its counts cannot all satisfy: with an
    emissivity of 0.1 and surroundings at 30 °C, the coldest pixels' counts are below what the
    reflection alone would give, so they have no temperature: NaN, exactly the pixels under one
    count level (the object's counts grow with the raw counts), counted in the metadata and a
    note; at 150 °C no pixel has one, and the frame is refused instead of returned all NaN."""
    from gaussianfusion_core.thermal.frame import ThermalParams

    path = FLIR / "t420.fff"
    frame = read_thermal(path, params=ThermalParams(emissivity=0.1, reflected_temperature=30.0))
    missing = np.isnan(frame.celsius)
    assert 0.05 < missing.mean() < 0.5
    assert frame.counts[missing].max() < frame.counts[~missing].min()
    assert frame.metadata["pixels_without_temperature"] == missing.sum()
    assert any(f"{missing.sum()} of {missing.size} pixels" in note for note in frame.metadata["notes"])
    with pytest.raises(InputError, match=r"t420.fff: 100 % of the pixels' counts lie outside the Planck range"):
        read_thermal(path, params=ThermalParams(emissivity=0.3, reflected_temperature=150.0))


def test_flir_radiometric_jpeg_reads_the_same_temperatures_as_its_fff(tmp_path):
    fff = (FLIR / "duo-pro-r.fff").read_bytes()
    jpeg = flir_jpeg(fff, tmp_path / "FLIR0001.jpg")
    assert is_radiometric(jpeg)
    np.testing.assert_array_equal(read_thermal(jpeg).celsius, read_thermal(FLIR / "duo-pro-r.fff").celsius)
    with pytest.raises(InputError, match="FLIR0002.jpg: corrupt FLIR JPEG: 10 of 11 FLIR segments"):
        read_thermal(flir_jpeg(fff, tmp_path / "FLIR0002.jpg", drop=3))


def test_flir_fff_with_a_little_endian_index_reads_too():
    frame = read_thermal(FLIR / "t420.fff")
    assert frame.camera.startswith("FLIR T420") and frame.celsius.shape == (240, 320)
    assert 15 < np.median(frame.celsius) < 35  # an indoor scene


def test_flir_jpeg_without_a_thermal_image_is_refused():
    with pytest.raises(InputError, match="exiftool-flir-i7-trimmed.jpg: FLIR raw thermal image is 8 × 8 × 3"):
        read_thermal(FLIR / "exiftool-flir-i7-trimmed.jpg")


def test_truncated_flir_frame_is_reported_with_its_name(tmp_path):
    broken = tmp_path / "cut.fff"
    broken.write_bytes((FLIR / "duo-pro-r.fff").read_bytes()[:400_000])
    with pytest.raises(InputError, match="cut.fff: corrupt FLIR data"):
        read_thermal(broken)


def test_flir_data_in_a_dji_file_takes_position_and_attitude_from_exif_gps_and_dji_xmp(tmp_path):
    """Derived: the real Duo Pro R FFF data wrapped as a Zenmuse XT/XT2 writes its frames (FLIR APP1
    segments in a JPEG with DJI's EXIF GPS block and drone-dji XMP); the values are a real M2EA
    frame's XMP, so position and attitude must come from there, not from the FFF GPS record."""
    from PIL import Image

    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "DJI", "XT2"
    exif.get_ifd(0x8825).update({1: "N", 2: (23.0, 3.0, 50.37), 3: "E", 4: (113.0, 20.0, 5.49), 5: b"\x00", 6: 133.2})
    xmp = (b'<x:xmpmeta><rdf:Description drone-dji:AbsoluteAltitude="+133.23" drone-dji:RelativeAltitude="+120.07" '
           b'drone-dji:GimbalYawDegree="+34.20" drone-dji:GimbalPitchDegree="-90.00" drone-dji:FlightYawDegree="+90.10"/>'
           b'</x:xmpmeta>')
    jpeg = flir_jpeg((FLIR / "duo-pro-r.fff").read_bytes(), tmp_path / "DJI_0001.jpg", exif=exif, xmp=xmp)
    frame = read_thermal(jpeg)
    assert frame.pose.position_source == "EXIF GPS"
    assert frame.pose.latitude == pytest.approx(23 + 3 / 60 + 50.37 / 3600)
    assert frame.pose.longitude == pytest.approx(113 + 20 / 60 + 5.49 / 3600)
    assert frame.pose.absolute_altitude == pytest.approx(133.23)  # DJI's AbsoluteAltitude before EXIF's
    assert (frame.pose.relative_altitude, frame.pose.gimbal_pitch, frame.pose.flight_yaw) == (120.07, -90.0, 90.1)
    np.testing.assert_array_equal(frame.celsius, read_thermal(FLIR / "duo-pro-r.fff").celsius)


def test_flir_measurement_parameters_can_be_overridden_like_dji_ones():
    from dataclasses import replace

    from gaussianfusion_core.thermal import ThermalParams

    embedded = read_thermal(FLIR / "duo-pro-r.fff")
    tuned = read_thermal(FLIR / "duo-pro-r.fff", params=ThermalParams(emissivity=0.9, distance=10.0))
    assert tuned.metadata["measurement"]["emissivity"] == pytest.approx(0.9)
    assert tuned.metadata["measurement"]["distance"] == 10.0 and tuned.metadata["distance_source"] == "manifest"
    constants = {k: embedded.metadata["calibration"][k] for k in FlirRadiometry.__dataclass_fields__
                 if k in embedded.metadata["calibration"]}
    plain = replace(FlirRadiometry(**constants), emissivity=0.9, object_distance=10.0)
    np.testing.assert_allclose(tuned.celsius, plain.celsius(read_thermal(FLIR / "duo-pro-r.fff").counts), atol=1e-4)
