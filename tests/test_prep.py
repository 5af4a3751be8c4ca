"""Cloud preparation on real LiDAR: crop, voxels, outliers, normals, spherical coordinates."""

import numpy as np
import pytest

from gaussianfusion_core.cloud import PointCloud, concat
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.io import read_cloud
from gaussianfusion_core.prep import (
    crop,
    estimate_normals,
    local_shape,
    remove_statistical_outliers,
    spherical_to_cartesian,
    statistical_outliers,
    voxel_downsample,
)
from tests.conftest import IGN_LAZ


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


def test_crop_keeps_exactly_the_points_inside_the_box(tile):
    low, high = tile.origin + [10, 10, 0], tile.origin + [20, 30, 100]
    kept = crop(tile, low, high)
    absolute = tile.absolute_xyz
    inside = np.all((absolute >= low) & (absolute <= high), axis=1)
    assert len(kept) == inside.sum() > 0


def test_voxel_downsample_keeps_one_centroid_per_occupied_voxel(tile):
    down = voxel_downsample(tile, 1.0)
    keys = np.floor(tile.xyz / 1.0).astype(int)
    assert len(down) == len(np.unique(keys, axis=0))
    first_voxel = np.all(keys == np.floor(down.xyz[0]).astype(int), axis=1)
    np.testing.assert_allclose(down.xyz[0], tile.xyz[first_voxel].mean(axis=0))
    assert set(down.attrs) == set(tile.attrs)


def test_statistical_outliers_flag_points_far_from_the_surface(tile):
    rng = np.random.default_rng(0)
    strays = PointCloud(tile.xyz[:30] + rng.uniform(20, 40, (30, 3)), tile.origin, tile.crs)
    with_strays = concat([tile.without_attrs(*tile.attrs), strays])
    noise = statistical_outliers(with_strays, k=8, multiplier=3.0)
    assert noise[-30:].all()
    assert noise[:-30].mean() < 0.02
    assert len(remove_statistical_outliers(with_strays)) == (~noise).sum()


def test_normals_are_unit_and_point_up_on_ground_and_roofs(tile):
    shape = local_shape(tile, k=20)
    np.testing.assert_allclose(np.linalg.norm(shape.normals, axis=1), 1, atol=1e-9)
    ground = tile.attrs["classification"] == 2
    assert (shape.normals[:, 2] >= 0).all()  # +Z orientation for aerial data
    assert np.median(shape.normals[ground, 2]) > 0.95
    assert (np.diff(shape.eigenvalues, axis=1) >= 0).all()
    normals = estimate_normals(tile.select(np.arange(2000)), k=10)
    assert {"normal_x", "normal_y", "normal_z"} <= set(normals.attrs)


def test_normals_can_face_a_sensor_position(tile):
    for sensor in (tile.origin + [25, 25, 1000], tile.origin + [25, 25, -1000], tile.origin + [-500, 0, 10]):
        normals = local_shape(tile, 20, towards=sensor).normals
        facing = np.einsum("ij,ij->i", normals, sensor - tile.absolute_xyz)
        assert (facing >= 0).all()


def test_spherical_coordinates_become_cartesian():
    xyz = spherical_to_cartesian([1.0, 2.0, 3.0], [0.0, np.pi / 2, np.pi / 2], [0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(xyz, [[0, 0, 1], [2, 0, 0], [0, 3, 0]], atol=1e-12)


def test_non_positive_voxel_is_refused(tile):
    with pytest.raises(InputError, match="voxel size must be positive"):
        voxel_downsample(tile, 0)


def test_normals_from_neighbours_already_found_equal_those_it_finds_itself_block_after_block(tile, monkeypatch):
    """``local_shape`` given each point's neighbours (a KD-tree query of more than k, nearest
    first) against its own queries, in blocks of 7,000 points (the IGN tile: nine blocks), but
    where the 20th and 21st neighbours tie."""
    import gaussianfusion_core.prep as prep
    from scipy.spatial import cKDTree

    monkeypatch.setattr(prep, "NEIGHBOUR_BLOCK", 7_000)
    distance, found = cKDTree(tile.xyz).query(tile.xyz, k=25, workers=-1)
    itself = local_shape(tile, 20)
    given = local_shape(tile, 20, at=np.arange(len(tile)), neighbours=found)
    untied = distance[:, 19] != distance[:, 20]
    np.testing.assert_allclose(given.normals[untied], itself.normals[untied], rtol=0, atol=1e-9)
    np.testing.assert_allclose(given.eigenvalues[untied], itself.eigenvalues[untied], rtol=0, atol=1e-12)
