"""Structure from motion of real radiometric thermal frames (DJI M2EA), georeferenced to GPS."""

import shutil

import numpy as np
import pytest

from gaussianfusion_core.sfm import reconstruct, similarity_transform
from gaussianfusion_core.thermal import read_thermal_frames
from tests.conftest import shared_data


@pytest.fixture(scope="module")
def all_frames(tmp_path_factory):
    """The 33 frames of ../shared/data, reconstructed once (about 40 s on 2 cores)."""
    folder = shared_data() / "thermal-m2ea-seq"
    return folder, reconstruct(folder, tmp_path_factory.mktemp("sfm33"))


@pytest.mark.slow
def test_33_thermal_frames_register_with_subpixel_error_and_gps_scale(all_frames):
    _, result = all_frames
    assert result.registered >= 30 and result.images == 33
    assert result.mean_reprojection_error < 1.0
    assert result.georeferenced and abs(result.scale_ratio - 1) < 0.05
    assert "UTM zone 49N" in result.message and len(result.cloud) > 5000


@pytest.mark.slow
def test_each_point_gets_a_temperature_inside_the_frames_range_consistent_across_views(all_frames):
    folder, result = all_frames
    frames = read_thermal_frames(sorted(folder.glob("*_T.JPG")))
    low = min(float(f.celsius.min()) for f in frames)
    high = max(float(f.celsius.max()) for f in frames)
    temperature = result.cloud.attrs["temperature"]
    assert np.isfinite(temperature).all()
    assert low <= temperature.min() and temperature.max() <= high
    assert (result.cloud.attrs["views"] >= 2).all()
    assert result.temperature_spread_median < 3.0  # °C between the views of one point
    assert 0 <= result.cloud.attrs["tau"].min() and result.cloud.attrs["tau"].max() <= 1


def test_frames_without_gps_reconstruct_unreferenced_and_say_so(tmp_path):
    source = sorted((shared_data() / "thermal-m2ea-seq").glob("*_T.JPG"))[:6]
    stripped = tmp_path / "no_gps"
    stripped.mkdir()
    for path in source:
        data = path.read_bytes().replace(b"drone-dji:GpsLatitude=", b"drone-dji:GpsLatitudX=")
        data = data.replace(b"\x25\x88\x04\x00", b"\x26\x88\x04\x00", 1)  # EXIF GPS IFD pointer → unknown tag
        (stripped / path.name).write_bytes(data)
    result = reconstruct(stripped, tmp_path / "work")
    assert not result.georeferenced and result.cloud.crs is None
    assert "without GPS" in result.message and "unreferenced" in result.message


def test_same_frames_and_seed_give_the_same_cloud(tmp_path):
    source = sorted((shared_data() / "thermal-m2ea-seq").glob("*_T.JPG"))[:6]
    folder = tmp_path / "six"
    folder.mkdir()
    for path in source:
        shutil.copy(path, folder / path.name)
    first = reconstruct(folder, tmp_path / "a", seed=3)
    second = reconstruct(folder, tmp_path / "b", seed=3)
    np.testing.assert_array_equal(first.cloud.absolute_xyz, second.cloud.absolute_xyz)


def test_similarity_transform_recovers_scale_rotation_and_translation():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(20, 3))
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    target = 3.5 * points @ rotation.T + [10, -4, 2]
    scale, found_rotation, translation = similarity_transform(points, target)
    assert scale == pytest.approx(3.5)
    np.testing.assert_allclose(found_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(translation, [10, -4, 2], atol=1e-12)
