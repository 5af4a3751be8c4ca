import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud, concat
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from tests.conftest import IGN_LAZ


@pytest.fixture(scope="module")
def tile() -> PointCloud:
    return read_cloud(IGN_LAZ)


def test_coordinates_are_float64_relative_to_origin(tile):
    assert tile.xyz.dtype == np.float64 and tile.origin.dtype == np.float64
    assert np.all(np.abs(tile.xyz) < 100)  # a 50 m tile: small offsets, not Lambert-93 millions
    assert tile.bounds()[0][1] > 6_000_000


def test_transform_relative_to_origin_matches_absolute_transform(tile):
    yaw = np.deg2rad(37.0)
    matrix = np.eye(4)
    matrix[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    matrix[:3, 3] = [12.5, -3.25, 0.75]
    moved = tile.transform(matrix)
    expected = tile.absolute_xyz @ matrix[:3, :3].T + matrix[:3, 3]
    np.testing.assert_allclose(moved.absolute_xyz, expected, rtol=0, atol=1e-6)


def test_a_moved_clouds_normals_are_the_pca_normals_of_the_moved_points(tile):
    """A rotation (37° about z, 10° about x) and the same scaled by 2: each moved normal is, up
    to its sign, the PCA normal found again on the moved points (``prep.local_shape``, k = 20),
    and unit."""
    from gaussianfusion_core.prep import local_shape

    part = tile.select(np.arange(3000))
    normals = local_shape(part, 20).normals.astype(np.float32)
    part = part.with_attrs(normal_x=normals[:, 0], normal_y=normals[:, 1], normal_z=normals[:, 2])
    yaw, roll = np.deg2rad(37.0), np.deg2rad(10.0)
    about_z = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    about_x = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    for scale in (1.0, 2.0):
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = scale * about_z @ about_x, [12.5, -3.25, 0.75]
        moved = part.transform(matrix)
        turned = np.column_stack([moved.attrs[f"normal_{axis}"] for axis in "xyz"]).astype(np.float64)
        again = local_shape(moved, 20).normals
        assert moved.attrs["normal_x"].dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(turned, axis=1), 1.0, atol=1e-6)
        np.testing.assert_allclose(np.abs((turned * again).sum(axis=1)), 1.0, atol=1e-4)


def test_select_subsample_and_concat_keep_attributes(tile):
    first, second = tile.select(np.arange(10)), tile.select(np.arange(10, 25))
    joined = concat([first, second])
    assert len(joined) == 25
    np.testing.assert_array_equal(joined.attrs["classification"], tile.attrs["classification"][:25])
    sample = tile.subsample(1000, seed=7)
    assert len(sample) == 1000
    np.testing.assert_array_equal(sample.xyz, tile.subsample(1000, seed=7).xyz)


def test_to_crs_round_trip_stays_within_a_millimetre(tile):
    geographic = tile.to_crs("EPSG:4326")
    assert geographic.bounds()[0][0] < 10  # longitude in degrees
    back = geographic.to_crs("EPSG:2154")
    np.testing.assert_allclose(back.absolute_xyz, tile.absolute_xyz, atol=1e-3)


def test_attribute_of_wrong_length_is_rejected(tile):
    with pytest.raises(InputError, match="attribute 'label'"):
        PointCloud(tile.xyz, tile.origin, attrs={"label": np.zeros(3)})
