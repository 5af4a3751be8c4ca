"""Projection of images onto points with z-buffer visibility, on real geometry."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gaussianfusion_core.io import read_cloud, read_raster
from gaussianfusion_core.prep import local_shape
from gaussianfusion_core.sfm import reconstruct
from gaussianfusion_core.transfer import PosedImage, project_orthophoto, project_posed_images, sample_raster
from tests.conftest import FLIGHTS, IGN_LAZ, IGN_RGB


@pytest.fixture(scope="module")
def tile():
    return read_cloud(IGN_LAZ)


def _under_canopy(tile, radius):
    """Ground points with a vegetation point more than 2 m above them within ``radius`` in XY."""
    classes = tile.attrs["classification"]
    ground, canopy = np.flatnonzero(classes == 2), np.flatnonzero(np.isin(classes, (4, 5)))
    pairs = cKDTree(tile.xyz[ground, :2]).sparse_distance_matrix(
        cKDTree(tile.xyz[canopy, :2]), radius, output_type="ndarray")
    above = tile.xyz[canopy[pairs["j"]], 2] > tile.xyz[ground[pairs["i"]], 2] + 2
    return np.unique(ground[pairs["i"][above]])


def _behind_canopy_on_the_ray(tile, camera_position, angle):
    """Ground points with a vegetation point nearer the camera within ``angle`` (radians) of their ray."""
    classes = tile.attrs["classification"]
    ground, canopy = np.flatnonzero(classes == 2), np.flatnonzero(np.isin(classes, (4, 5)))
    rays = tile.absolute_xyz - camera_position
    depth = -rays[:, 2]
    slopes = rays[:, :2] / depth[:, None]  # tangent-plane coordinates of each point's ray
    pairs = cKDTree(slopes[ground]).sparse_distance_matrix(cKDTree(slopes[canopy]), angle, output_type="ndarray")
    nearer = depth[canopy[pairs["j"]]] < depth[ground[pairs["i"]]] - 1.0
    return ground[pairs["i"][nearer]], canopy[pairs["j"][nearer]]


def test_ground_under_a_canopy_does_not_take_the_canopys_orthophoto_colour(tile):
    hidden = _under_canopy(tile, radius=0.1)
    assert len(hidden) > 50
    plain = sample_raster(tile, read_raster(IGN_RGB), ["red", "green", "blue"])
    seen = project_orthophoto(tile, read_raster(IGN_RGB), ["red", "green", "blue"])
    assert (plain.confidence[hidden] > 0).all()  # plain sampling paints them with the canopy
    occluded = seen.confidence[hidden] == 0
    assert occluded.mean() > 0.9  # the few left share no 0.4 m z-buffer cell with their canopy point
    assert np.isnan(seen.values["red"][hidden][occluded]).all()
    assert (seen.confidence > 0).mean() > 0.6  # the rest still takes its colour


def test_a_point_hidden_behind_nearer_geometry_does_not_take_that_pixel(tile):
    """Real geometry, a nadir pinhole camera 150 m above the tile (the pose is made up)."""
    centre = tile.absolute_xyz.mean(axis=0)
    rotation = np.diag([1.0, -1.0, -1.0])  # looking down: camera +Z is world −Z
    camera_position = centre + [0, 0, 150]
    image = np.arange(1000 * 1000, dtype=np.float64).reshape(1000, 1000)  # each pixel its own id
    posed = PosedImage(image, rotation, -rotation @ camera_position, 2000.0, (500.0, 500.0))
    result = project_posed_images(tile, [posed], ["pixel"], cell_px=1, depth_tolerance=0.005)
    behind, occluder = _behind_canopy_on_the_ray(tile, camera_position, angle=0.02 / 150)
    assert len(behind) > 20
    pixel = result.values["pixel"]
    took_occluders_pixel = np.isclose(pixel[behind], pixel[occluder], atol=0.5)  # NaN never matches
    assert not took_occluders_pixel.any()
    assert (result.confidence[behind] == 0).all()
    assert (result.confidence > 0).mean() > 0.5


@pytest.mark.slow   # about 30 s (stop 37, in the suite): the default suite keeps under its 10 minutes
def test_projected_thermal_frames_agree_with_the_temperatures_along_the_tracks(tmp_path):
    result = reconstruct(FLIGHTS / "thermal-m2ea" / "frames", tmp_path / "sfm")
    cloud = result.cloud
    projected = project_posed_images(cloud, result.posed_frames, ["temperature"], local_shape(cloud, 10).normals)
    difference = np.abs(projected.values["temperature"] - cloud.attrs["temperature"])
    assert (projected.confidence > 0).mean() > 0.95
    assert np.nanmedian(difference) < 1.0  # °C: the same pixels, chosen by incidence rather than median
